"""uwbledger.radio -- what a DWM1001-class UWB node measures, and when.

* :class:`RadioParams` -- error model parameters (defaults fitted to a real
  DWM1001 recording, see docs/radio.md);
* :func:`simulate_tof` / :func:`simulate_tdoa` -- vectorised SS-TWR ranges and
  passive TDoA range differences (metres);
* the air-time schedule: :func:`k_for_rates`, :func:`round_duration_s`,
  :func:`localization_rates`, :class:`Schedule` (time-stamped exchanges);
* :class:`TickMeasurements` -- one tick's ranges and range differences, the
  type every measurement source yields.
"""

from uwbledger.radio.measurements import TickMeasurements
from uwbledger.radio.models import (
    MeasurementFlags,
    RadioParams,
    RadioParamsError,
    correct_range_bias,
    draw_node_biases,
    pair_bias,
    simulate_tdoa,
    simulate_tof,
)
from uwbledger.radio.schedule import (
    Exchange,
    LocalizationRates,
    Schedule,
    exchanges_per_round,
    k_for_rates,
    k_max_pairwise,
    localization_rates,
    round_duration_s,
    round_pairs,
)

__all__ = [
    "Exchange", "LocalizationRates", "MeasurementFlags", "RadioParams", "RadioParamsError", "Schedule",
    "TickMeasurements",
    "correct_range_bias", "draw_node_biases", "exchanges_per_round", "k_for_rates", "k_max_pairwise",
    "localization_rates", "pair_bias", "round_duration_s", "round_pairs", "simulate_tdoa", "simulate_tof",
]
