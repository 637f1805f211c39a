"""controller_target: the MCU firmware emulator (TCP client of the plant)."""
