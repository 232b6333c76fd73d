"""Crop geometry of the ViT baseline (geometry/crops.py; to_tensor: data/crops.py): square padded boxes, image
borders, normals window."""

import numpy as np
import pytest
import torch

from thor2exp.camera import Intrinsics
from thor2exp.errors import EmptyMask
from thor2exp.data.crops import IMAGENET_MEAN, IMAGENET_STD, to_tensor
from thor2exp.geometry.crops import CropBox, CropParams, extract_box, make_crop, square_box
from thor2exp.geometry.surface_normals import surface_normal_image

INTR = Intrinsics(300.0, 300.0, 60.0, 50.0, 120, 100)


def _mask(H, W, r0, r1, c0, c1):
    m = np.zeros((H, W), bool)
    m[r0:r1 + 1, c0:c1 + 1] = True
    return m


def _pattern(H, W):
    r, c = np.mgrid[0:H, 0:W]
    return np.stack([r % 256, c % 256, (r + c) % 256], -1).astype(np.uint8)


def test_square_box_interior_and_rectangular():
    b = square_box(_mask(100, 120, 40, 59, 30, 49), pad=0.1)
    assert b == CropBox(38, 28, 24)
    b = square_box(_mask(100, 120, 40, 49, 30, 59), pad=0.1)  # 10 tall, 30 wide
    assert b.side == 36 and b.top == 45 - 18 and b.left == 45 - 18
    assert square_box(_mask(100, 120, 50, 50, 60, 60), pad=0.1, min_side=16).side == 16
    with pytest.raises(EmptyMask):
        square_box(np.zeros((5, 5), bool))


@pytest.mark.parametrize("corner", ["top_left", "bottom_right"])
def test_box_at_image_border_is_zero_padded(corner):
    H, W = 100, 120
    m = _mask(H, W, 0, 9, 0, 9) if corner == "top_left" else _mask(H, W, 90, 99, 110, 119)
    box = square_box(m, pad=0.5)
    assert box.side == 20
    if corner == "top_left":
        assert (box.top, box.left) == (-5, -5)
    else:
        assert (box.top, box.left) == (85, 105) and box.bottom == H + 5 and box.right == W + 5
    rgb = _pattern(H, W) + 1  # no zero pixel inside the image
    crop = make_crop(rgb, None, m, INTR, CropParams(size=20, pad=0.5))
    assert crop.box == box
    inside = np.zeros((20, 20), bool)
    if corner == "top_left":
        inside[5:, 5:] = True
        assert np.array_equal(crop.rgb[5:, 5:], rgb[0:15, 0:15])
    else:
        inside[:15, :15] = True
        assert np.array_equal(crop.rgb[:15, :15], rgb[85:100, 105:120])
    assert (crop.rgb[~inside] == 0).all() and (crop.rgb[inside] > 0).all()
    assert (crop.normals == 0).all()  # no depth given
    assert crop.mask.sum() == 100  # the 10 x 10 mask, centred
    big = make_crop(rgb, None, m, INTR, CropParams(size=224, pad=0.5))
    assert big.rgb.shape == (224, 224, 3) and big.normals.shape == (224, 224, 3) and big.mask.shape == (224, 224)
    assert big.rgb.dtype == np.uint8


def test_normal_crop_equals_frame_normals_in_the_box():
    H, W = INTR.height, INTR.width
    n0 = np.array([0.3, -0.2, -1.0]); n0 /= np.linalg.norm(n0)
    r, c = np.mgrid[0:H, 0:W].astype(float)
    q = np.stack([(c - INTR.cx) / INTR.fx, (r - INTR.cy) / INTR.fy, np.ones_like(r)], -1)
    depth = (float(n0 @ [0, 0, 1.0]) / (q @ n0)).astype(np.float32)
    full = surface_normal_image(depth, INTR)
    for m in (_mask(H, W, 30, 49, 40, 69), _mask(H, W, 0, 19, 100, 119)):  # interior and at the border
        box = square_box(m, pad=0.2)
        crop = make_crop(_pattern(H, W), depth, m, INTR, CropParams(size=box.side, pad=0.2))
        ref = extract_box(full, box)
        assert np.array_equal(crop.normals, ref)
        assert (crop.normals.reshape(-1, 3).max(1) > 0).sum() > 0


def test_mask_background_and_tensor_normalisation():
    H, W = 100, 120
    m = _mask(H, W, 40, 59, 30, 49)
    crop = make_crop(_pattern(H, W) + 1, None, m, INTR, CropParams(size=24, mask_background=True))
    assert (crop.rgb[~crop.mask] == 0).all() and (crop.rgb[crop.mask] > 0).all()
    x = to_tensor(np.full((2, 4, 4, 3), 255, np.uint8))
    assert x.shape == (2, 3, 4, 4) and x.dtype == torch.float32
    want = (1 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    assert np.allclose(x[1, :, 2, 3].numpy(), want, atol=1e-6)
    assert to_tensor(np.zeros((4, 4, 3), np.uint8)).shape == (3, 4, 4)
