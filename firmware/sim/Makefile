# The simulator harness: ../build/simrig (libsimavr), and its own small AVR test program
# ../build/sim-test/simtest.elf (tests/test_firmware_sim.py runs it under simrig).
# Called by the firmware's Makefile as `$(MAKE) -C sim`; variables of that make's command line
# (BUILD, RATE_HZ, CC, CFLAGS...) reach this one through MAKEFLAGS, so none of them is used here.

SIM_OUT      := ../build
SIM_HOSTCC   ?= cc
SIM_CFLAGS   := -std=gnu11 -O2 -g -Wall -Wextra -Wno-unused-parameter $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
# libsimavr pulls in libelf itself; -lelf would need libelf-dev's libelf.so, which Debian's
# libsimavr-dev does not install
SIM_LDLIBS   := -lsimavr -lutil -lm

SIM_AVRCC    ?= avr-gcc
SIM_AVRFLAGS := -mmcu=atmega2560 -DF_CPU=16000000UL -Os -g -std=gnu11 -Wall -Wextra

.PHONY: all clean
all: $(SIM_OUT)/simrig $(SIM_OUT)/sim-test/simtest.elf

# the trace decodes frames with the firmware's own CRC and COBS (core/frame.c)
$(SIM_OUT)/simrig: simrig.c ../core/frame.c ../core/frame.h ../../dmdl/plants/_models.h Makefile
	@mkdir -p $(SIM_OUT)
	$(SIM_HOSTCC) $(SIM_CFLAGS) -o $@ simrig.c ../core/frame.c $(SIM_LDLIBS)

$(SIM_OUT)/sim-test/simtest.elf: test/simtest.c Makefile
	@mkdir -p $(SIM_OUT)/sim-test
	$(SIM_AVRCC) $(SIM_AVRFLAGS) -o $@ test/simtest.c

clean:
	rm -f $(SIM_OUT)/simrig
	rm -rf $(SIM_OUT)/sim-test
