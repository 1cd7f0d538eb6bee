# Build the standalone RK4 simulator against an exported ROM:
#   llnn export RUN_DIR --out ROM_DIR
#   make ROM_DIR=/path/to/ROM_DIR
#   ./simulate_rom 0.01 1000 1.5  0.0 0.0  0.0 0.0  0.5 0.0
ROM_DIR ?= rom
CC      ?= gcc
CFLAGS  ?= -O3 -march=native

simulate_rom: simulate_rom.c $(ROM_DIR)/c/rom.c $(ROM_DIR)/c/rom.h
	$(CC) $(CFLAGS) -I$(ROM_DIR)/c -o $@ simulate_rom.c $(ROM_DIR)/c/rom.c -lm

clean:
	rm -f simulate_rom

.PHONY: clean
