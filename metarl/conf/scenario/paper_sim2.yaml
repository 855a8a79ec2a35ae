# The paper's simulation 2: the same family and reference under the disturbance of eq5.2,
# d = (-80 sin 10 t, 30 cos 10 t) N m, from t = 0; Table 3's gains.
description: "the paper's sim 2: the Table 2 family (+-50 %), the paper's reference, the disturbance eq5.2, Table 3's gains"
plant: table2
uncertainty_pct: 50.0
references: paper
events: {disturbance: true}
