# Build the encoder sketch for the Arduino UNO (ATmega328P) with Debian's arduino-mk:
#   apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk
#   make            -> build-uno/qspm_encoders.hex
#   make upload     -> flash a board on $(MONITOR_PORT)
BOARD_TAG    = uno
ARDUINO_DIR  = /usr/share/arduino
MONITOR_PORT ?= /dev/ttyACM0
OBJDIR       ?= build-$(BOARD_TAG)
# Debian's arduino-core (1.8.7) with gcc-avr 5.4: its String class uses the C99 macro
# DECIMAL_DIG, which gcc 5's <float.h> defines only for C; define it from the builtin.
CXXFLAGS_STD = -std=gnu++11
CXXFLAGS    += -DDECIMAL_DIG=__DECIMAL_DIG__
include /usr/share/arduino/Arduino.mk
