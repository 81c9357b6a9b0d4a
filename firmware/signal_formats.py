"""Raw signal formats of the bus, generated from dbc/abs_hil.dbc by `abs-hil codegen`.

Do not edit: change the DBC and regenerate. NAME = (bits, signed, frac_bits, raw_min, raw_max);
the physical value is raw * 2**-frac_bits."""

# SIM_TICK 0x010, 5 bytes, every 1 ms
SIM_TICK_TICK = (32, False, 0, 0, 4294967295)
SIM_TICK_STOP_REQUEST = (1, False, 0, 0, 1)

# SIM_TICK_ACT 0x011, 5 bytes, every 1 ms
SIM_TICK_ACT_TICK = (32, False, 0, 0, 4294967295)
SIM_TICK_ACT_STOP_REQUEST = (1, False, 0, 0, 1)

# MOTOR_CMD 0x050, 4 bytes, every 1 ms
MOTOR_CMD_CRC = (8, False, 0, 0, 255)
MOTOR_CMD_COUNTER = (4, False, 0, 0, 15)
MOTOR_CMD_DRIVE_ENABLE = (1, False, 0, 0, 1)
MOTOR_CMD_CURRENT_CMD = (16, True, 10, -32768, 32767)

# MOTOR_FB 0x060, 8 bytes, every 1 ms
MOTOR_FB_CRC = (8, False, 0, 0, 255)
MOTOR_FB_COUNTER = (4, False, 0, 0, 15)
MOTOR_FB_MOTOR_CURRENT = (16, True, 10, -32768, 32767)
MOTOR_FB_MOTOR_SPEED = (16, True, 5, -32768, 32767)
MOTOR_FB_PRESSURE_SENSOR = (16, False, 4, 0, 65535)

# PRESSURE_CMD 0x0A0, 8 bytes, every 2 ms
PRESSURE_CMD_CRC = (8, False, 0, 0, 255)
PRESSURE_CMD_COUNTER = (4, False, 0, 0, 15)
PRESSURE_CMD_PRESSURE_CMD = (16, False, 4, 0, 65535)
PRESSURE_CMD_SECOC_FRESHNESS = (8, False, 0, 0, 255)
PRESSURE_CMD_SECOC_MAC = (24, False, 0, 0, 16777215)

# EMA_STATUS 0x0B0, 6 bytes, every 2 ms
EMA_STATUS_CRC = (8, False, 0, 0, 255)
EMA_STATUS_COUNTER = (4, False, 0, 0, 15)
EMA_STATUS_FLT_CMD_TIMEOUT = (1, False, 0, 0, 1)
EMA_STATUS_FLT_MOTOR_FB = (1, False, 0, 0, 1)
EMA_STATUS_FLT_OVER_CURRENT = (1, False, 0, 0, 1)
EMA_STATUS_FLT_OVER_PRESSURE = (1, False, 0, 0, 1)
EMA_STATUS_PRESSURE_FB = (16, False, 4, 0, 65535)
EMA_STATUS_MOTOR_CURRENT = (16, True, 10, -32768, 32767)

# WHEEL_SPEED 0x100, 6 bytes, every 2 ms
WHEEL_SPEED_CRC = (8, False, 0, 0, 255)
WHEEL_SPEED_COUNTER = (4, False, 0, 0, 15)
WHEEL_SPEED_OMEGA1 = (16, False, 6, 0, 65535)
WHEEL_SPEED_OMEGA2 = (16, False, 6, 0, 65535)

# WHEEL_SPEED_MAC 0x101, 6 bytes, every 2 ms
WHEEL_SPEED_MAC_CRC = (8, False, 0, 0, 255)
WHEEL_SPEED_MAC_COUNTER = (4, False, 0, 0, 15)
WHEEL_SPEED_MAC_SECOC_FRESHNESS = (8, False, 0, 0, 255)
WHEEL_SPEED_MAC_SECOC_MAC = (24, False, 0, 0, 16777215)

# AIRCRAFT_SPEED 0x110, 4 bytes, every 2 ms
AIRCRAFT_SPEED_CRC = (8, False, 0, 0, 255)
AIRCRAFT_SPEED_COUNTER = (4, False, 0, 0, 15)
AIRCRAFT_SPEED_WEIGHT_ON_WHEELS = (1, False, 0, 0, 1)
AIRCRAFT_SPEED_VX = (16, False, 8, 0, 65535)

# PILOT_BRAKE 0x120, 4 bytes, every 10 ms
PILOT_BRAKE_CRC = (8, False, 0, 0, 255)
PILOT_BRAKE_COUNTER = (4, False, 0, 0, 15)
PILOT_BRAKE_PILOT_DEMAND = (16, False, 4, 0, 65535)

# ABS_STATUS 0x200, 8 bytes, every 2 ms
ABS_STATUS_CRC = (8, False, 0, 0, 255)
ABS_STATUS_COUNTER = (4, False, 0, 0, 15)
ABS_STATUS_MODE = (4, False, 0, 0, 15)
ABS_STATUS_SLIP = (16, False, 16, 0, 65535)
ABS_STATUS_SLIP_REF = (16, False, 16, 0, 65535)
ABS_STATUS_FLT_WHEEL_SPEED = (1, False, 0, 0, 1)
ABS_STATUS_FLT_AIRCRAFT_SPEED = (1, False, 0, 0, 1)
ABS_STATUS_FLT_EMA_STATUS = (1, False, 0, 0, 1)
ABS_STATUS_FLT_PILOT = (1, False, 0, 0, 1)
ABS_STATUS_FLT_EMA_REPORTED = (1, False, 0, 0, 1)

# ABS_FRICTION 0x201, 8 bytes, every 10 ms
ABS_FRICTION_CRC = (8, False, 0, 0, 255)
ABS_FRICTION_COUNTER = (4, False, 0, 0, 15)
ABS_FRICTION_SURFACE = (4, False, 0, 0, 15)
ABS_FRICTION_LAMBDA_STAR_EST = (16, False, 16, 0, 65535)
ABS_FRICTION_LAMBDA_MAX_EST = (16, False, 16, 0, 65535)
ABS_FRICTION_MU_STAR_EST = (12, False, 12, 0, 4095)
ABS_FRICTION_CONFIDENCE = (4, False, 0, 0, 15)
