# The controllers see measured signals: a 16-bit encoder (quantum 2 pi / 2^16 = 9.59e-5 rad) with white noise of
# 1e-4 rad on q, and the velocity from a filtered difference of the measured q (first order, 200 rad/s); the metrics
# judge the true q. The Table 2 family, the paper's reference, +25 % of m2 at 22 s.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
description: "sensor noise: a 16-bit encoder with 1e-4 rad noise, velocity from a 200 rad/s filtered difference; the Table 2 family (+-50 %), +25 % payload at 22 s"
plant: table2
uncertainty_pct: 50.0
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
sensor: {noise_std: 1.0e-4, quantum: 9.587379924285257e-05, velocity: filtered_difference, cutoff: 200.0}
rise: {k: 70.0}
