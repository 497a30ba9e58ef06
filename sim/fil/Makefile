# The simavr core of the firmware-in-the-loop harness, as a shared library for ctypes.
# Debian: apt-get install simavr libsimavr-dev (pkg-config simavr fails: name the dirs).
# rigd builds it itself before the first `rigd sim --fil` (rigd/build.py); `make` here does the same.
BUILD := build
CFLAGS := -O2 -fPIC -Wall -Wextra -Wno-unused-parameter -I/usr/include/simavr
SIMAVR_H := /usr/include/simavr/sim_avr.h
$(BUILD)/libfil.so: fil.c
	@test -f $(SIMAVR_H) || { echo "sim/fil: $(SIMAVR_H) missing: sudo apt-get install simavr libsimavr-dev"; exit 1; }
	mkdir -p $(BUILD)
	gcc $(CFLAGS) -shared -o $@ fil.c -lsimavr
clean:
	rm -rf $(BUILD)
