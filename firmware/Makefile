# Rig firmware for the ATmega328P (Arduino Uno/Nano), with avr-gcc and avr-libc.
#   make              build build/rig.elf and build/rig.hex, print flash/RAM, check budgets
#   make host-test    build and run the host unit tests of the portable core (gcc)
#   make flash PORT=/dev/ttyACM0   flash through the Arduino bootloader (avrdude)
MCU      := atmega328p
F_CPU    := 16000000UL
# mavgen needs pymavlink: use the active virtualenv, else the project's .venv, else python3
# (`make PYTHON=...` overrides; rigd flash passes the interpreter rigd runs in)
PYTHON   ?= $(firstword $(wildcard $(VIRTUAL_ENV)/bin/python ../.venv/bin/python) python3)
BUILD    := build
DIALECT  := ../rigd/link/dialect/rigd.xml
MAVGEN   := ../rigd/link/dialect/mavgen_dialect.py
MAVHDR   := $(BUILD)/mavlink/rigd/mavlink.h
FLASH_BUDGET := 16384
RAM_BUDGET   := 1024

CC       := avr-gcc
CFLAGS   := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu99 -Wall -Wextra -Wno-address-of-packed-member \
            -ffunction-sections -fdata-sections -Isrc -I$(BUILD)/mavlink
LDFLAGS  := -mmcu=$(MCU) -Wl,--gc-sections
SRC      := src/main_avr.c src/core.c

.PHONY: all size host-test flash clean
all: $(BUILD)/rig.hex size

$(MAVHDR): $(DIALECT) $(MAVGEN)
	@$(PYTHON) -c "import pymavlink" 2>/dev/null || { echo "firmware: $(PYTHON) has no pymavlink: make PYTHON=/path/to/venv/bin/python, or pip install pymavlink"; exit 1; }
	$(PYTHON) $(MAVGEN) --lang C --out $(BUILD)/mavlink

$(BUILD)/rig.elf: $(SRC) src/core.h src/rig_config.h $(MAVHDR)
	$(CC) $(CFLAGS) $(LDFLAGS) -o $@ $(SRC)

$(BUILD)/rig.hex: $(BUILD)/rig.elf
	avr-objcopy -O ihex -R .eeprom $< $@

# flash = .text + .data; static RAM = .data + .bss + .noinit
size: $(BUILD)/rig.elf
	@avr-size -A $< | awk -v fb=$(FLASH_BUDGET) -v rb=$(RAM_BUDGET) \
	  '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} \
	   END{printf "flash %d B of %d, static RAM %d B of %d (stack high-water: PARAM STACK_FREE)\n", t+d, fb, d+b+n, rb; \
	       if (t+d>fb || d+b+n>rb) {print "over budget"; exit 1}}'

HOST_CFLAGS := -O1 -g -std=gnu99 -Wall -Wextra -Wno-address-of-packed-member -Isrc -I$(BUILD)/mavlink \
               -fsanitize=address,undefined
$(BUILD)/test_core: test/test_core.c src/core.c src/core.h src/rig_config.h $(MAVHDR)
	gcc $(HOST_CFLAGS) -o $@ test/test_core.c src/core.c

host-test: $(BUILD)/test_core
	./$(BUILD)/test_core

PORT ?= /dev/ttyACM0
flash: $(BUILD)/rig.hex
	avrdude -p m328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
