"""The ego vehicle: nuPlan's Chrysler Pacifica, as NAVSIM scores it.

The ego state's reference point is the rear axle. Box geometry relative to the rear axle: the front
bumper is 4.049 m ahead, the rear bumper 1.127 m behind, so the box centre is 1.461 m ahead.
"""

EGO_LENGTH = 5.176  # m
EGO_WIDTH = 2.297  # m
EGO_HEIGHT = 1.777  # m (rendering only)
EGO_WHEELBASE = 3.089  # m
EGO_REAR_AXLE_TO_CENTER = 1.461  # m from the rear axle forward to the box centre
EGO_FRONT_LENGTH = EGO_LENGTH / 2 + EGO_REAR_AXLE_TO_CENTER  # 4.049 m, rear axle to front bumper
EGO_REAR_LENGTH = EGO_LENGTH / 2 - EGO_REAR_AXLE_TO_CENTER  # 1.127 m, rear axle to rear bumper
