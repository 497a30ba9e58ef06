# The simavr core of the firmware-in-the-loop harness, as a shared library for ctypes.
# Debian: apt-get install simavr libsimavr-dev (pkg-config simavr fails: name the dirs).
BUILD := build
CFLAGS := -O2 -fPIC -Wall -Wextra -Wno-unused-parameter -I/usr/include/simavr
$(BUILD)/libfil.so: fil.c
	mkdir -p $(BUILD)
	gcc $(CFLAGS) -shared -o $@ fil.c -lsimavr
clean:
	rm -rf $(BUILD)
