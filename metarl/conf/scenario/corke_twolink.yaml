# Another arm: Corke's two-link arm (metarl/conf/plant/corke_twolink.yaml: 1 kg links of 1 m, point masses mid-link), its
# family within +-50 %, the paper's reference, +25 % of m2 at 22 s; its own CGAN (trained and cached on first use).
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (the oracle holds 100 of 100 seed-1 plants with
# it from x(0) = 0, against 67 with Table 3's k = 20; docs/benchmark.md).
# NOT WELL POSED YET: on this light arm k = 70 over-gains the loop (the oracle lost 35 of 50 plants in the first benchmark run);
# the gains must come from its inertia relative to Table 2's (docs/benchmark.md, "Not yet for Corke's arm").
description: "another arm: Corke's two-link (1 kg, 1 m links) within +-50 %, the paper's reference, +25 % payload on link 2 at 22 s"
plant: corke_twolink
uncertainty_pct: 50.0
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
rise: {k: 70.0}
