# References never tuned on: one per plant, drawn within the CGAN's reference ranges (offsets, first harmonics; the
# paper's omega), seeded by the population; the Table 2 family within +-50 %, +25 % of m2 at 22 s.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
description: "held-out references: one per plant within the CGAN's ranges, the Table 2 family (+-50 %), +25 % payload on link 2 at 22 s"
plant: table2
uncertainty_pct: 50.0
references: random
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
rise: {k: 70.0}
