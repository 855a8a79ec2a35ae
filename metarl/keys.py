"""TensorDict keys of the closed loop, declared once.

Keys are nested by what they hold: the plant's measured state at the top level, the reference
under ``"ref"``, the feedforward (steady-state) control under ``"ff"``, the regulator under
``"reg"``, the fault detector under ``"fault"``, privileged plant information (for oracles and analysis only) under
``"plant"``.
"""

TIME = "t"
POS = "x"  # measured joint positions x (rad)
VEL = "x_dot"  # measured joint velocities (rad/s)
ACTION = "action"  # applied control u (N m)

REF_POS = ("ref", "x")  # desired x_d(t)
REF_VEL = ("ref", "x_dot")  # desired velocity
REF_ACC = ("ref", "x_ddot")  # desired acceleration
REF_COEFFS = ("ref", "coeffs")  # TFS coefficients C_xd of x_d (eq3.13)
REF_OMEGA = ("ref", "omega")  # fundamental frequency of x_d

LATENT_Z = ("latent", "z")  # the CGAN latent z: the steady-state policy's tunable parameters
FF_COEFFS = ("ff", "coeffs")  # generated TFS coefficients C_uss-hat (eq16)

FF_U = ("ff", "u")  # steady-state (feedforward) control u_ss-hat
FF_DU_DZ = ("ff", "du_dz")  # d u_ss-hat / d z = Phi^T dGen/dz, (B, n, l_z): the adaptor's chain rule (eq3.22)

REG_E = ("reg", "e")  # filtered tracking error e (eq18)
REG_U = ("reg", "u")  # regulation control u_reg (eq17)
REG_INTEGRAL = ("reg", "integral")  # RISE integral state (eq17)
REG_U0 = ("reg", "u0")  # u(0), subtracted from u for the paper's u_new = u - u(0)
REG_BETA = ("reg", "beta")  # adaptive beta-hat of the baseline

CRITIC_V = ("critic", "v")  # critic output weights v, per plant (eq4.81)
CRITIC_FEATURES = ("critic", "a")  # a(t) = tanh(Gamma [X; u]) (eq4.81)
CRITIC_FEATURES_PREV = ("critic", "a_prev")  # a(t - dt), for a_dot by a backward difference
CRITIC_VALUE = ("critic", "value")  # V-hat(X, u)
CRITIC_REWARD = ("critic", "reward")  # r = exp(-J) (eq3.19)
CRITIC_TD = ("critic", "td_error")  # continuous TD error (eq3.20)
REPLAY_B = ("critic", "replay_b")  # sum_i a_i r_i over the recorded points (eq4.10)
REPLAY_M = ("critic", "replay_m")  # sum_i a_i (a_dot_i - gamma a_i)^T over the recorded points (eq4.10)
REPLAY_LAMBDA_MIN = ("critic", "lambda_min")  # lambda_min(Pi), Pi = sum_i a_i a_i^T (eq4.11)
REPLAY_COUNT = ("critic", "replay_count")  # recorded points held

ADAPT_W = ("adapt", "w")  # adaptor weights w_j, (B, l_z, n) (eq4.82, eq4.12)
ADAPT_INTEGRAL = ("adapt", "integral")  # int_0^t v^T Lambda_j |e|^2 dtau of eq4.14, (B, l_z)
ADAPT_Z_INIT = ("adapt", "z0")  # z(0), (B, l_z)
ADAPT_LAMBDA_MIN = (
    "adapt",
    "lambda_min",
)  # lambda_min of the windowed adaptation's excitation matrix int_W Y^T Y dt / |W| (metarl.modules.latent_window)
ADAPT_RESIDUAL = ("adapt", "residual")  # its relative fit residual over the window
ADAPT_INFO = (
    "adapt",
    "info",
)  # the composite law's information matrix (inverse covariance of z-hat), carried, (B, l_z, l_z)
ADAPT_GAIN = (
    "adapt",
    "gain",
)  # Gamma of the tracking laws z_dot = -Gamma Y_z^T e, (B, l_z, l_z) (metarl.modules.latent_tracking)
ADAPT_PREDICTION_RATE = (
    "adapt",
    "prediction_rate",
)  # tracking_composite: kappa Gamma g / |W|, the prediction term's rate held over a block, (B, l_z)
ADAPT_EXCITATION = ("adapt", "excitation")  # int_0^t Y_z^T Y_z dt of the tracking laws, (B, l_z, l_z)
ADAPT_UPDATES = ("adapt", "updates")  # latent updates taken so far, (B, 1)
ADAPT_BOUND_HITS = ("adapt", "bound_hits")  # of those, the ones cut by the trust region or the box projection, (B, 1)
ADAPT_GRAD = ("adapt", "v_lambda")  # v^T Lambda_j = eta_w dV/du du/dz_j, (B, l_z) (eq4.13)

EKF_MEAN = ("ekf", "mean")  # EKF state estimate [q, q_dot, theta], (B, 2n + P)
EKF_COV = ("ekf", "cov")  # its covariance, (B, 2n + P, 2n + P)
EKF_THETA = ("ekf", "theta")  # estimated plant parameters theta-hat, (B, P)
EKF_U_PREV = ("ekf", "u_prev")  # the control applied over the last period

SLI_DELTA = (
    "sli",
    "delta",
)  # Slotine-Li: the base-parameter estimate, pi-hat = pi_nominal + half_width * delta, (B, K)
SLI_THETA = ("sli", "theta")  # pi-hat itself, (B, K) (logged)
SLI_YP_F = ("sli", "yp_f")  # the composite law's low-passed momentum regressor, (B, n, K)
SLI_YR_F = ("sli", "yr_f")  # its low-passed remainder regressor, (B, n, K)
SLI_U_F = ("sli", "u_f")  # its low-passed applied torque, (B, n)
SLI_U_PREV = ("sli", "u_prev")  # the control applied over the last period (the filter's input)

NN_WEIGHTS = ("nn", "weights")  # online-adapted output weights of the RISE-NN baseline

AGENT_U = ("agent", "u")  # an RL agent's residual torque, held between its actions (metarl.agents)
AGENT_COUNT = ("agent", "count")  # control periods since the episode began (the agent acts every action_repeat)
AGENT_H = ("agent", "h")  # the recurrent agent's LSTM state h, per plant (B, 1, hidden)
AGENT_C = ("agent", "c")  # and its cell state c

FAULT_COEFFS = ("fault", "coeffs")  # TFS coefficients C_u of the applied u over the last period
FAULT_SCORE = ("fault", "score")  # discriminator verdict D(C_u | C_xd, omega), held between evaluations
FAULT_FILTERED = ("fault", "filtered")  # its low-pass
FAULT_ALARM = ("fault", "alarm")  # latched fault flag
FAULT_TIME = ("fault", "time")  # time of the alarm (inf while none)

PLANT_PARAMS = ("plant", "params")  # privileged: true plant parameters (oracles, analysis)
PLANT_DISTURBANCE = ("plant", "disturbance")  # privileged: disturbance d(t) acting now
PLANT_POS = (
    "plant",
    "x",
)  # privileged: the true joint positions, when a sensor model makes the measured x differ (metrics, reward)

IS_INIT = "is_init"  # written by torchrl's InitTracker at reset
