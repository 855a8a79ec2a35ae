# A payload on the other link: +50 % of m1 at 22 s (the paper's is on link 2); the Table 2 family, the paper's reference.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
description: "a payload on link 1: +50 % of m1 at 22 s, the Table 2 family (+-50 %), the paper's reference"
plant: table2
uncertainty_pct: 50.0
events: {load_time: 22.0, load_frac: 0.5, load_param: m1}
rise: {k: 70.0}
