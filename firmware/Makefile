# dmdl-rig firmware (docs/hardware.md).
#   make -C firmware                          build/dmdl-rig.elf, .hex (60 Hz) and build/simrig
#   make -C firmware RATE_HZ=200 BUILD=build/200
#   make -C firmware host-test                the portable core and its test program, for the host
#   make -C firmware clean
# Other settings of config.h: make ... BAUD=1000000, or CFLAGS_EXTRA='-DMICROSTEPS=8'.

MCU     ?= atmega2560
F_CPU   ?= 16000000UL
RATE_HZ ?= 60
BUILD   ?= build
CC_AVR  ?= avr-gcc
OBJCOPY ?= avr-objcopy
SIZE    ?= avr-size
HOSTCC  ?= cc

DEFS := -DF_CPU=$(F_CPU) -DRATE_HZ=$(RATE_HZ)
ifdef BAUD
DEFS += -DBAUD=$(BAUD)UL
endif

AVR_CFLAGS := -mmcu=$(MCU) -O2 -std=gnu99 -Wall -Wextra -ffunction-sections \
	-fdata-sections -fshort-enums $(DEFS) $(CFLAGS_EXTRA)
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

CORE := core/frame.c core/rig.c core/stepper.c
AVR_SRC := avr/main.c avr/uart.c avr/hw.c
HEADERS := config.h $(wildcard core/*.h avr/*.h)
OBJS := $(patsubst %.c,$(BUILD)/obj/%.o,$(CORE) $(AVR_SRC))

HOST_CFLAGS := -std=c99 -O2 -Wall -Wextra -DRATE_HZ=$(RATE_HZ) $(CFLAGS_EXTRA)

.PHONY: all firmware sim host-test clean size
all: firmware sim

firmware: $(BUILD)/dmdl-rig.elf $(BUILD)/dmdl-rig.hex

$(BUILD)/obj/%.o: %.c $(HEADERS) Makefile
	@mkdir -p $(dir $@)
	$(CC_AVR) $(AVR_CFLAGS) -c $< -o $@

$(BUILD)/dmdl-rig.elf: $(OBJS)
	$(CC_AVR) $(AVR_LDFLAGS) $(OBJS) -o $@
	$(SIZE) -C --mcu=$(MCU) $@ 2>/dev/null || $(SIZE) $@

$(BUILD)/dmdl-rig.hex: $(BUILD)/dmdl-rig.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/dmdl-rig.elf
	$(SIZE) -A $<

# the simulator harness (firmware/sim/, its own Makefile) writes build/simrig; only for the
# default build directory, and only when its sources are there
sim:
ifeq ($(BUILD),build)
	@if [ -f sim/Makefile ]; then $(MAKE) -C sim; else echo "firmware/sim/Makefile missing: no simrig"; fi
endif

host-test: build/host/host_test

build/host/host_test: $(CORE) test/host_test.c $(HEADERS) Makefile
	@mkdir -p build/host
	$(HOSTCC) $(HOST_CFLAGS) -Icore $(CORE) test/host_test.c -o $@

clean:
	rm -rf build
