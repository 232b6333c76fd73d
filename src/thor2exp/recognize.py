"""Moved to :mod:`thor2exp.robot.recognize` (issue 24). This module only re-exports the recogniser's public names,
so that ``from thor2exp.recognize import Recognizer`` keeps working; new code imports from
``thor2exp.robot.recognize``."""

from .robot.recognize import DESCRIBE_JSON, STAGES, Recognition, Recognizer, bundle_library

__all__ = ["Recognition", "Recognizer", "bundle_library", "DESCRIBE_JSON", "STAGES"]
