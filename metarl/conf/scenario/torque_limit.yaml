# Actuators that saturate: |u_1| <= 400 N m, |u_2| <= 160 N m, about 90 % of the family's largest steady-state control (443 / 173 N m
# on its +50 % corner; 155 / 61 N m on the Table 2 arm): the limit binds on the heavy corner of the family, whose regulator still
# holds it (the oracle: 49 of 50 seed-1 plants; with 300 / 120 N m 46 of 50, with 350 / 140 N m 48 of 50). The Table 2 family, the paper's reference, +25 % of m2 at 22 s.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
description: "a torque limit: |u| <= (400, 160) N m, the Table 2 family (+-50 %), the paper's reference, +25 % payload at 22 s"
plant: table2
uncertainty_pct: 50.0
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
actuator: {torque_limit: [400.0, 160.0]}
rise: {k: 70.0}
