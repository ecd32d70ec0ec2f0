"""Physical constants and the nominal figures of the camera (see docs/protocol.md)."""

#: Speed of light in vacuum, m/s.
SPEED_OF_LIGHT_M_S = 299_792_458.0
#: Base modulation frequency f0 of the sweep, Hz; f_n = n * f0.
BASE_FREQUENCY_HZ = 0.7937e6
#: Highest frequency index n of the paper's sweep (77 * f0 = 61.1 MHz).
MAX_FREQUENCY_INDEX = 77
#: Sensor geometry of the PMD19k-2.
SENSOR_WIDTH = 160
SENSOR_HEIGHT = 120
BUCKETS = 4
ADC_BITS = 16
#: Integration time limits of the board, microseconds.
MIN_INTEGRATION_TIME_US = 1.0
MAX_INTEGRATION_TIME_US = 1_000_000.0
#: The paper's integration time, microseconds.
DEFAULT_INTEGRATION_TIME_US = 47_000.0
