"""Hardware side of qspm: the encoder board (protocol, pyserial driver, UNO firmware), the
Simplex Motion drives (Modbus RTU register map and bus), the device configuration, and the
simulated device that speaks both protocols on pseudo-terminals."""
