"""RGB-D ViT baseline: CPU inference latency per crop (ViT-B/16 and ViT-Tiny, late fusion, batch 1 and 32) and
the crop pipeline's throughput.

* ``vit``: ``RGBDViT`` random init, eval mode, ``torch.inference_mode``, float32 on the CPU, late fusion (the
  shared encoder runs on the RGB and the normal crop: 2 images per object). Latency per crop = batch time / batch.
  ViT-B at batch 32 is slow on 2 cores: one timed pass in ``--quick`` (and 3 otherwise).
* ``crops``: a 1280 x 720 UW-IS-size frame with six 120 x 140-pixel objects: ``make_crop`` (box, normals with hole
  filling on the box window, resize to 224) per object from decoded arrays, and the whole path from the PNG files
  (``UWISReader.load`` + six crops); and the cached path (uint8 crops -> ImageNet-normalised tensors, batch 32).

No target in the issue; reported for comparison with the descriptor pipeline. ``python benchmarks/run.py vit``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from benchmarks.util import median_time, result


def _vit_rows(quick: bool) -> list[dict]:
    import torch

    from thor2exp.models.vit import RGBDViT, ViTParams

    rows = []
    threads = torch.get_num_threads()
    plan = {("vit_tiny_patch16_224", 1): (3, 10), ("vit_tiny_patch16_224", 32): (1, 3),
            ("vit_base_patch16_224", 1): (1, 5), ("vit_base_patch16_224", 32): (0, 3)}
    for (arch, batch), (warm, rep) in plan.items():
        if quick:
            rep = 1 if batch == 32 else 3
            warm = min(warm, 1)
        model = RGBDViT(ViTParams(arch=arch), n_classes=17).eval()
        x = torch.randn(batch, 3, 224, 224)
        with torch.inference_mode():
            t = median_time(lambda: model(x, x), repeat=rep, warmup=warm)
        rows.append(result(f"{arch} late fusion, batch {batch}: latency per crop (CPU fp32, {threads} threads)",
                           t / batch * 1e3, "ms", batch_seconds=round(t, 4), repeats=rep))
        del model
    return rows


def _frame(root: Path, rng: np.random.Generator):
    import cv2
    import yaml

    images = root / "41" / "images"
    images.mkdir(parents=True)
    H, W = 720, 1280
    r, c = np.mgrid[0:H, 0:W]
    depth = (1200 + 0.3 * c + 0.2 * r).astype(np.uint16)  # a tilted plane, millimetres
    depth[rng.random((H, W)) < 0.03] = 0  # holes
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    labels = np.zeros((H, W), np.uint8)
    names = {}
    for k, name in enumerate(("mug", "bowl", "hammer", "plate", "padlock", "spoon"), start=1):
        rr, cc = 100 + 80 * k, 150 + 160 * k
        labels[rr - 60:rr + 60, cc - 70:cc + 70] = k
        names[name] = {"label": k}
    cv2.imwrite(str(images / "000000_rgb.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(images / "000000_depth.png"), depth)
    cv2.imwrite(str(images / "000000_labels.png"), labels)
    (images / "000000_poses.yaml").write_text(yaml.safe_dump(names))


def _crop_rows(quick: bool) -> list[dict]:
    from thor2exp.data.crops import CropDataset
    from thor2exp.data.uwis import UWISReader
    from thor2exp.geometry.crops import CropParams, make_crop

    rng = np.random.default_rng(0)
    rep = 3 if quick else 10
    params = CropParams()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        _frame(Path(tmp), rng)
        reader = UWISReader(tmp)
        fid = reader.frame_ids()[0]
        frame = reader.load(fid)
        ids = sorted(frame.instances)
        assert len(ids) == 6

        def crops_only():
            for i in ids:
                make_crop(frame.rgb, frame.depth_m, frame.mask(i), frame.intrinsics, params)

        t = median_time(crops_only, repeat=rep, warmup=1)
        rows.append(result("crop pipeline from a decoded 1280x720 frame (box + normals + resize 224)",
                           len(ids) / t, "crops/s", ms_per_crop=round(t / len(ids) * 1e3, 3)))

        def load_and_crop():
            f = reader.load(fid)
            for i in ids:
                make_crop(f.rgb, f.depth_m, f.mask(i), f.intrinsics, params)

        t = median_time(load_and_crop, repeat=rep, warmup=1)
        rows.append(result("crop pipeline from PNG files (UWISReader.load + 6 crops)", len(ids) / t, "crops/s",
                           ms_per_frame=round(t * 1e3, 2)))
    n = 256
    arr = rng.integers(0, 256, (n, 224, 224, 3), dtype=np.uint8)
    ds = CropDataset([(arr, arr.copy())], np.stack([np.zeros(n, np.int64), np.arange(n)], 1), np.zeros(n, np.int64))
    perm = rng.permutation(n)[:32]
    t = median_time(lambda: ds.__getitems__(perm), repeat=rep * 3, warmup=1)
    rows.append(result("cached crops -> normalised tensors (batch 32, RGB + normals)", 32 / t, "crops/s"))
    return rows


def run(quick: bool = False) -> list[dict]:
    return _crop_rows(quick) + _vit_rows(quick)
