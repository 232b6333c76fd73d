"""ONNX export of a model library for embedded runtimes, and an onnxruntime :class:`Predictor` (docs/recognize.md).

``export_onnx(library_dir)`` writes ``model.onnx`` (the softmax of the model in eval mode: dropout off, batch
norm with its running statistics; a dynamic batch axis) into every model folder, runs it with onnxruntime on
``check_rows`` random rows and raises when any probability differs from torch's by more than ``atol``.
:class:`OnnxPredictor` has :class:`~thor2exp.eval.library.LibraryPredictor`'s interface and runs those files, so
``Recognizer.load(..., backend="onnx")`` makes the same decision code run on onnxruntime. Needs the optional
packages ``onnx`` and ``onnxruntime`` (pinned in pyproject's ``onnx`` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = ["ONNX_FILE", "export_onnx", "OnnxPredictor"]

ONNX_FILE = "model.onnx"


def _ort():
    try:
        import onnxruntime as ort
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ConfigError("backend onnx needs onnxruntime: pip install 'thor2exp[onnx]'") from e
    return ort


def _session(path: Path):
    ort = _ort()
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


class _Softmax:
    """nn.Module wrapper whose forward is ThorMLP.predict_proba (built lazily: torch is imported on use)."""

    def __new__(cls, model):
        import torch

        class M(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, x):
                return self.m.predict_proba(x)

        return M(model)


def export_onnx(library_dir: str | Path, check_rows: int = 64, atol: float = 1e-5, seed: int = 0) -> list[Path]:
    """Export every model of the library to ONNX and check onnxruntime against torch; returns the files."""
    import torch

    from ..eval.library import resolve_library_dir
    from ..models.library import ModelLibrary

    lib = ModelLibrary.load(resolve_library_dir(library_dir))
    rng = np.random.default_rng(seed)
    out = []
    for key in lib:
        lm = lib[key]
        model = lm.model
        model.eval()
        wrapper = _Softmax(model).eval()
        d = int(lm.info["input_dim"])
        x = rng.random((check_rows, d), dtype=np.float32)
        path = Path(lm.path) / ONNX_FILE
        with torch.inference_mode():
            ref = wrapper(torch.from_numpy(x)).numpy()
        torch.onnx.export(wrapper, (torch.from_numpy(x[:2]),), str(path), input_names=["x"], output_names=["p"],
                          dynamic_axes={"x": {0: "n"}, "p": {0: "n"}}, dynamo=False)
        got = _session(path).run(["p"], {"x": x})[0]
        err = float(np.abs(got - ref).max())
        if not err <= atol:
            path.unlink(missing_ok=True)
            raise ConfigError(f"{path}: onnxruntime and torch disagree by {err:.3g} (> {atol}); not exported")
        out.append(path)
    return out


class OnnxPredictor:
    """:class:`~thor2exp.eval.decision.Predictor` over a library's ``model.onnx`` files (onnxruntime, 1 thread per
    session). ``threads``: sessions of different models run concurrently on that many Python threads
    (:meth:`predict_many`; onnxruntime releases the GIL in ``run``), as
    :class:`~thor2exp.eval.library.LibraryPredictor`.
    Every session is created here, once, so no frame pays for building one."""

    def __init__(self, library: Any, threads: int = 1):
        from ..eval.library import LibraryPredictor, make_pool

        meta = LibraryPredictor(library)  # the class list / dims checks, one implementation
        self.library, self.class_names, self._meta = library, meta.class_names, meta
        self.max_layers, self.families = meta.max_layers, meta.families
        missing = [str(Path(library[k].path)) for k in library if not (Path(library[k].path) / ONNX_FILE).is_file()]
        if missing:
            raise ConfigError(f"backend onnx: no {ONNX_FILE} in {missing[:3]} ({len(missing)} model folders); run "
                              f"thor2exp.robot.onnx_export.export_onnx on the library first")
        self._sessions: dict[tuple[str, str, int], Any] = {k: _session(Path(library[k].path) / ONNX_FILE)
                                                           for k in library}
        self._pool = make_pool(threads, "thor2exp-onnx")

    def per_layer_dim(self, family: str) -> int:
        return self._meta.per_layer_dim(family)

    def has(self, family: str, view_set: str, layers: int) -> bool:
        return self._meta.has(family, view_set, layers)

    def predict(self, family: str, view_set: str, layers: int, x: np.ndarray) -> np.ndarray:
        s = self._sessions[(family, view_set, int(layers))]
        return s.run(["p"], {"x": np.ascontiguousarray(x, dtype=np.float32)})[0]

    def predict_many(self, requests: list[tuple[str, str, int, np.ndarray]]) -> list[np.ndarray]:
        """``predict`` of each (family, view_set, layers, x), concurrently on ``threads`` threads."""
        from ..eval.library import run_requests

        return run_requests(self.predict, requests, self._pool)

    def close(self) -> None:
        self._meta.close()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
