"""Long-term settlement: the threshold law (Eqs. 7-9) and the iterative loop with checkpoints."""

from tz3d.settlement.loop import TrackResponse, accumulate_settlement, differential_settlement, track_response_2d
from tz3d.settlement.passage import max_force_per_wheel
from tz3d.settlement.threshold import settlement_per_passage, settlement_rate, step_cycles, threshold_force

__all__ = ["TrackResponse", "accumulate_settlement", "differential_settlement", "track_response_2d", "max_force_per_wheel",
           "settlement_per_passage", "settlement_rate", "step_cycles", "threshold_force"]
