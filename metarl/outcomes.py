"""How a run's plants are judged, shared by the loop, the benchmark and the analysis (a base module: it imports nothing
of metarl)."""

HOLD_TOL = 0.05  # rad: the oracle holds a plant when its RMS x-tilde over the last RMS window is at most this
# in run_controller's values under on_divergence="hold": when each plant left the box (inf: it did not)
DIVERGED = "diverged_at"
