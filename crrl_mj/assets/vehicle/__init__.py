"""The crrl_mj passenger car: MJCF files and every name/number the runtime needs.

Keeping the names here (MuJoCo Playground's constants-module habit) means no MJCF name
string is repeated elsewhere in the code base.
"""

from __future__ import annotations

from pathlib import Path

DIR = Path(__file__).resolve().parent
VEHICLE_XML = DIR / "vehicle.xml"
SCENE_XML = DIR / "scene.xml"

# Body / joint / actuator / camera names inside vehicle.xml (before attachment prefixes).
CHASSIS = "chassis"
ROOT_JOINT = "root"
CORNERS = ("fl", "fr", "rl", "rr")
STEER_JOINTS = ("fl_steer", "fr_steer")
ROLL_JOINTS = tuple(f"{c}_roll" for c in CORNERS)
DRIVEN_ROLL_JOINTS = ("rl_roll", "rr_roll")
STEER_ACTUATORS = ("fl_steer", "fr_steer")
DRIVE_ACTUATORS = ("rl_drive", "rr_drive")
BRAKE_ACTUATORS = tuple(f"{c}_brake" for c in CORNERS)
# Per corner (CORNERS order), read by the tyre model (crrl_mj.envs.tyres):
WHEEL_BODIES = tuple(f"{c}_wheel" for c in CORNERS)
CORNER_BODIES = ("fl_knuckle", "fr_knuckle", "rl_carrier", "rr_carrier")  # parents of the wheels
SUSPENSION_JOINTS = tuple(f"{c}_suspension" for c in CORNERS)
CORNER_STEER_JOINTS = ("fl_steer", "fr_steer", None, None)
TYRE_GEOMS = tuple(f"vehicle-{c}_tyre" for c in CORNERS)
DRIVE_BY_CORNER = (None, None, "rl_drive", "rr_drive")
HOLD_ACTUATORS = tuple(f"{c}_hold" for c in CORNERS)  # brake pre-sliding deflection (act)
HUB_SITES = tuple(f"{c}_hub" for c in CORNERS)
HUB_VELOCITY_SENSORS = tuple(f"{c}_hub_velocity" for c in CORNERS)
SUSPENSION_POS_SENSORS = tuple(f"{c}_suspension_pos" for c in CORNERS)
SUSPENSION_VEL_SENSORS = tuple(f"{c}_suspension_vel" for c in CORNERS)
TYRE_CONTACT_SENSORS = tuple(f"{c}_tyre_contact" for c in CORNERS)
PRESET_TEXT = "vehicle_preset"  # text element naming the car's dynamics preset
SEGMENTATION_CAMERA = "segmentation"
TRACK_CAMERA = "track"

# Geometry (must match vehicle.xml).
LENGTH_M = 4.5
WIDTH_M = 1.9
HEIGHT_M = 1.5
WHEELBASE_M = 2.7
TRACK_M = 1.6
WHEEL_RADIUS_M = 0.34
REST_HEIGHT_M = 0.538  # chassis origin height when resting on its springs and tyres
MASS_KG = 1520.0
CAMERA_WIDTH = 160
CAMERA_HEIGHT = 80
CAMERA_HFOV_DEG = 125.0

# Steering: the "virtual centre wheel" angle at full lock; Ackermann splits it per wheel.
MAX_STEER_RAD = 0.6
STEER_JOINT_LIMIT_RAD = 0.75

# Powertrain (see crrl_mj.envs.vehicle.powertrain_torque).
MAX_WHEEL_TORQUE_NM = 650.0  # per driven wheel
FORWARD_TOP_SPEED_KMH = 60.0  # speed target at full drive; the policy's 0.4 cap -> 24 km/h
REVERSE_TOP_SPEED_KMH = 15.0  # reverse gear target at |a| = 1; the recovery -0.3 -> 4.5 km/h
SPEED_BAND_KMH = 4.0  # speed error at which the drive saturates
REGEN_FRACTION = 0.15  # torque fraction used to slow down when coasting
MAX_THROTTLE = 0.4  # paper: throttle a >= 0 maps to a * 0.4 of full drive
COMMAND_BLEND = 0.1  # paper: applied = 0.9 * previous + 0.1 * new
