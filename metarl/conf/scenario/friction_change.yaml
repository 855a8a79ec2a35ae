# Friction changes mid-run: every Coulomb and viscous coefficient x3 at 22 s (wear, cold grease); the Table 2 family,
# the paper's reference.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
description: "a friction change: every friction coefficient x3 at 22 s, the Table 2 family (+-50 %), the paper's reference"
plant: table2
uncertainty_pct: 50.0
fault: {kind: friction, time: 22.0, friction_factor: 3.0}
rise: {k: 70.0}
