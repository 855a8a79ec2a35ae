# The paper's simulation 1 (Mahmoudi & Sadati, sec. 5): the Table 2 arm's family within +-50 %, the paper's reference
# x_d = (pi/4 + 0.2 cos 2 pi t, sin 2 pi t) from x(0) = 0, +25 % of m2 (a payload on link 2) at 22 s; Table 3's gains.
description: "the paper's sim 1: the Table 2 family (+-50 %), the paper's reference, +25 % payload on link 2 at 22 s, Table 3's gains"
plant: table2
uncertainty_pct: 50.0
references: paper
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
