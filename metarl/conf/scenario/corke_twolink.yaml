# Another arm: Corke's two-link arm (metarl/conf/plant/corke_twolink.yaml: 1 kg links of 1 m, point masses mid-link), the
# paper's reference, +25 % of m2 at 22 s; its own CGAN (trained and cached on first use).
# Family and gains: the light arm's +-50 % family spans 134x in inertia (its lightest corner's smallest eigenvalue of M is 1 %
# of the Table 2 nominal's, its heaviest's largest 1.42x), and no single RISE gain holds it: the oracle holds 19 / 39 / 45 /
# 42 / 15 of 50 seed-1 plants with k = 5 / 10 / 20 / 29 / 70 (k = 70, the Table 2 family's, over-gains the light corners: a
# discrete-time instability within milliseconds). So the family is +-25 %, which Table 3's gains hold: 50 of 50.
description: "another arm: Corke's two-link (1 kg, 1 m links) within +-25 %, Table 3's gains, the paper's reference, +25 % payload on link 2 at 22 s"
plant: corke_twolink
uncertainty_pct: 25.0
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
