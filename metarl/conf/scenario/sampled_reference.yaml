# A reference known only as samples: the paper's x_d recorded at 100 Hz with 1 mrad of encoder noise, its frequency
# drifting up by 5 % over the 40 s (omega from 2 pi to 1.05 x 2 pi). The plants track the least-squares quintic spline
# through the samples (knots every 0.1 s); the controllers are told nothing of its TFS description: those that read one
# (the CGAN's) encode it online with the FourierEncoder (eq3.13) at the head of their chain, from omega0 = 2 pi and the
# offset x_d(0). The Table 2 family within +-50 %, +25 % of m2 at 22 s.
# Gains: Table 3 with k + 1 scaled by the family's bound on the inertia relative to the nominal, (1 + p)^3 for masses and
# lengths within +-p (an inertia ~ m l^2): 21 x 1.5^3 - 1 = 70 for p = 50 % (as the other Table 2 scenarios).
description: "sampled reference: the paper's recorded at 100 Hz with 1 mrad noise and a 5 % frequency drift, encoded online; the Table 2 family (+-50 %), +25 % payload at 22 s"
plant: table2
uncertainty_pct: 50.0
references: paper
reference: {recording: {rate_hz: 100.0, noise: 1.0e-3, drift: 0.05, seed: 0}, knot_spacing: 0.1}
events: {load_time: 22.0, load_frac: 0.25, load_param: m2}
rise: {k: 70.0}
