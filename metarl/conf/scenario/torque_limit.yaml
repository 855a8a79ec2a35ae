# Actuators that saturate: |u_1| <= 300 N m, |u_2| <= 120 N m (the family's steady-state control peaks at 443 / 173 N m on
# its +50 % corner, 155 / 61 N m on the Table 2 arm). The Table 2 family, the paper's reference, +25 % of m2 at 22 s.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
description: "a torque limit: |u| <= (300, 120) N m, the Table 2 family (+-50 %), the paper's reference, +25 % payload at 22 s"
plant: table2
uncertainty_pct: 50.0
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
actuator: {torque_limit: [300.0, 120.0]}
rise: {k: 70.0}
