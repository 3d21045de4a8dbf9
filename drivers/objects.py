"""The CANopen objects rtctl reads and writes, by name: CiA 301 (communication), CiA 402
(the drive) and CiA 406 (the encoder). One table for the master's drivers and the
simulated devices, so that no object index is a bare number outside drivers/."""

from __future__ import annotations

# CiA 301: the communication profile area 0x1000..0x1FFF.
COMMUNICATION_AREA = range(0x1000, 0x2000)
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
SYNC_PERIOD = 0x1006  # communication cycle period, us
CONSUMER_HEARTBEAT = 0x1016  # :01 = node id << 16 | timeout ms
PRODUCER_HEARTBEAT = 0x1017  # ms
IDENTITY = 0x1018  # :01 vendor id, :02 product code, :03 revision, :04 serial number
PDO_PARAMETERS = range(0x1400, 0x1C00)  # every PDO's communication and mapping parameters
RPDO1_COMMUNICATION = 0x1400  # :01 COB-ID, :02 transmission type, :05 deadline ms
RPDO1_MAPPING = 0x1600
TPDO1_COMMUNICATION = 0x1800
TPDO1_MAPPING = 0x1A00

# CiA 402: the drive.
ABORT_CONNECTION = 0x6007  # what the drive does when the master goes quiet
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064  # position units (increments, or the feed constant's)
TARGET_TORQUE = 0x6071  # per mille of the rated torque
MAX_TORQUE = 0x6072  # per mille of the rated torque
RATED_TORQUE = 0x6076  # mN*m
TORQUE_ACTUAL = 0x6077  # per mille of the rated torque
POSITION_ENCODER_RESOLUTION = 0x608F  # increments per motor revolution (:01 / :02)
GEAR_RATIO = 0x6091  # motor revolutions per shaft revolution (:01 / :02)
FEED_CONSTANT = 0x6092  # position units per shaft revolution (:01 / :02)
DIGITAL_INPUTS = 0x60FD  # bit 0 the negative limit switch, bit 1 the positive
SUPPORTED_DRIVE_MODES = 0x6502  # bit 9: cyclic synchronous torque

# CiA 406: the encoder.
MEASURING_UNITS_PER_REVOLUTION = 0x6001
PRESET_VALUE = 0x6003
POSITION_VALUE = 0x6004
