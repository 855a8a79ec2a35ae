"""TensorDict keys of the closed loop, declared once.

Keys are nested by what they hold: the plant's measured state at the top level, the reference
under ``"ref"``, the feedforward (steady-state) control under ``"ff"``, the regulator under
``"reg"``, privileged plant information (for oracles and analysis only) under ``"plant"``.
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

REG_E = ("reg", "e")  # filtered tracking error e (eq18)
REG_U = ("reg", "u")  # regulation control u_reg (eq17)
REG_INTEGRAL = ("reg", "integral")  # RISE integral state (eq17)
REG_U0 = ("reg", "u0")  # u(0), subtracted from u for the paper's u_new = u - u(0)
REG_BETA = ("reg", "beta")  # adaptive beta-hat of the baseline

NN_WEIGHTS = ("nn", "weights")  # online-adapted output weights of the RISE-NN baseline

PLANT_PARAMS = ("plant", "params")  # privileged: true plant parameters (oracles, analysis)
PLANT_DISTURBANCE = ("plant", "disturbance")  # privileged: disturbance d(t) acting now

IS_INIT = "is_init"  # written by torchrl's InitTracker at reset
