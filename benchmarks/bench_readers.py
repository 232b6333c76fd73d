"""Reader speed: decoding one real-size UW-IS frame and parsing an OCID organised point cloud.

* ``uwis``: a 1280 x 720 frame in the exact UW-IS layout (written here with OpenCV: RGB PNG, uint16 millimetre
  depth, 8-bit labels, poses.yaml) read through ``UWISReader.load`` (decode, checks, mm -> m, instances).
* ``pcd``: a 640 x 480 organised cloud (x y z rgb label, NaNs for invalid pixels) written with
  ``thor2exp.data.pcd.write_pcd`` in binary and ASCII, read back by ``read_organized_points``.

No target in the issues; reported so that data-loading cost can be compared with the descriptor cost.
``python benchmarks/run.py readers [--quick]``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from benchmarks.util import median_time, result


def _uwis_frame(root: Path, rng: np.random.Generator) -> None:
    import cv2
    import yaml

    images = root / "41" / "images"
    images.mkdir(parents=True)
    rgb = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    depth = rng.integers(300, 2400, (720, 1280)).astype(np.uint16)
    labels = np.zeros((720, 1280), np.uint8)
    names = {}
    for k, name in enumerate(("mug", "bowl", "hammer", "plate", "padlock", "spoon"), start=1):
        r, c = 100 + 80 * k, 150 + 160 * k
        labels[r - 60:r + 60, c - 70:c + 70] = k
        names[name] = {"label": k}
    fid = "000000"
    cv2.imwrite(str(images / f"{fid}_rgb.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(images / f"{fid}_depth.png"), depth)
    cv2.imwrite(str(images / f"{fid}_labels.png"), labels)
    (images / f"{fid}_poses.yaml").write_text(yaml.safe_dump(names))


def run(quick: bool = False) -> list[dict]:
    from thor2exp.data.pcd import pack_rgb, read_organized_points, write_pcd
    from thor2exp.data.uwis import UWISReader

    rng = np.random.default_rng(0)
    rep = 3 if quick else 15
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _uwis_frame(tmp / "uwis", rng)
        reader = UWISReader(str(tmp / "uwis"))
        fid = reader.frame_ids()[0]
        frame = reader.load(fid)
        assert frame.rgb.shape == (720, 1280, 3) and len(frame.instances) == 6
        rows.append(result("UW-IS 1280x720 frame: load (decode + checks + mm -> m)",
                           median_time(lambda: reader.load(fid), rep) * 1e3, "ms"))

        h, w = 480, 640
        z = rng.uniform(0.5, 1.5, h * w).astype(np.float32)
        z[rng.random(h * w) < 0.1] = np.nan
        vv, uu = np.divmod(np.arange(h * w), w)
        fields = {"x": ((uu - 319.5) * z / 570.3).astype(np.float32), "y": ((vv - 239.5) * z / 570.3).astype(np.float32),
                  "z": z, "rgb": pack_rgb(rng.integers(0, 256, (h * w, 3), dtype=np.uint8)),
                  "label": rng.integers(0, 10, h * w).astype(np.uint32)}
        for data, r in (("binary", rep), ("ascii", max(2, rep // 5))):
            path = tmp / f"cloud_{data}.pcd"
            write_pcd(path, fields, w, h, data=data)
            pts = read_organized_points(path, (h, w))
            assert pts.shape == (h, w, 3)
            rows.append(result(f"OCID 640x480 organised pcd ({data}): read_organized_points",
                               median_time(lambda: read_organized_points(path, (h, w)), r, warmup=1) * 1e3, "ms",
                               file_mib=round(path.stat().st_size / 2**20, 2)))
    return rows
