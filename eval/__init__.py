"""Trajectory evaluation: association, SE3/Sim3/4-DoF alignment, ATE/RPE/segments, reports.

Pure library (no dataset readers): callers pass :class:`vio.types.Trajectory`
objects. Plots (matplotlib) are imported only by :mod:`vio.eval.plots` and the
report writer.
"""

from vio.eval.align import AlignmentResult, align
from vio.eval.config import Alignment, DeltaUnit, EvalConfig, RpeSpec
from vio.eval.evaluate import EvalResult, evaluate

__all__ = ["Alignment", "AlignmentResult", "DeltaUnit", "EvalConfig", "EvalResult", "RpeSpec", "align", "evaluate"]
