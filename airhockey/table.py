"""Table, objects and device constants (SI units). Sources in docs/SIMULATOR.md."""

LENGTH = 1.948  # m, along x; the user defends x = -LENGTH/2, the opponent x = +LENGTH/2
WIDTH = 1.038  # m, along y
GOAL_WIDTH = 0.25  # m
PUCK_RADIUS = 0.03165  # m
MALLET_RADIUS = 0.04815  # m
PUCK_DAMPING = (0.21, 0.26)  # 1/s, velocity decay rate, drawn per trial
RIM_RESTITUTION_NORMAL = 0.79
RIM_RESTITUTION_TANGENT = 0.84
MALLET_RESTITUTION = 0.70  # puck-mallet, normal component in the mallet's frame

DT = 0.01  # s: 100 Hz, so a ~9 s trial has ~905 timesteps as in the paper
STUCK_SPEED = 0.03  # m/s: a puck slower than this ...
STUCK_TIME = 1.5  # s: ... for this long is reset

# Haptic device: the handle moves in a small workspace mapped onto the user's half of the table.
HANDLE_SCALE = 8.0  # table metres per handle metre
HANDLE_ORIGIN = (-LENGTH / 4, 0.0)  # table point under the handle's centre
DEVICE_DAMPING = 2.0  # N s/m, the device's own viscous friction
GUIDE_STIFFNESS = 200.0  # N/m, robot spring toward the planner's reference (handle units)
GUIDE_DAMPING = 4.0  # N s/m
GUIDE_FORCE_LIMIT = 6.0  # N, device force saturation
