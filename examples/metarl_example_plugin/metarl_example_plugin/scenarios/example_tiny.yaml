description: "the example plugin's task: the Table 2 family (+-40 %), 1.5 s, +25 % of m2 at 1 s"
plant: table2
uncertainty_pct: 40.0
t_final: 1.5
events: {load_time: 1.0, load_frac: 0.25}
