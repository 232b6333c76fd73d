"""The robot: one call from an RGB-D frame and its instance masks to labels, with a trained library and no Hydra
(docs/recognize.md).

* :mod:`.recognize`: :class:`~thor2exp.robot.recognize.Recognizer` (frame -> list of ``Recognition``),
  ``bundle_library`` (a library folder that carries its descriptor parameters and colour network);
* :mod:`.app`: ``thor2-recognize`` (a folder of frames -> ``predictions.jsonl``, drawings, a summary);
* :mod:`.onnx_export`: the optional ONNX backend (``export_onnx``, ``OnnxPredictor``).

Nothing below imports this package; ``thor2exp.recognize`` re-exports the recogniser's names for older code.
"""
