# Leonard's lane change in plain C: the exported MPC controller against the generated model.
#   make                        -> export, build and run (prints the trajectory, then one JSON line)
#   make build                  -> only build $(OUT)
#   make HORIZON=20 STEPS=100   -> another horizon / run length (own build folder)
#   make OUT=/tmp/x BUILD=/tmp/b CFLAGS=...   (what tests/test_embed_mpc.py does)
#   make CPPFLAGS=-DMPC_PROFILE BUILD=...      -> controller with phase times in mpc_info
# Exporting needs the project's Python (make .venv/.eomc-installed at the root); the program
# itself needs only a C99 compiler, libc and libm.
ROOT    := ../..
PY      ?= $(ROOT)/.venv/bin/python
GEN     ?= $(ROOT)/generated/leonard
HORIZON ?= 50
STEPS   ?= 150
BUILD   ?= build/N$(HORIZON)_S$(STEPS)
OUT     ?= $(BUILD)/lane_change
CC      := gcc
CFLAGS  ?= -O3 -std=c99 -Wall -Werror
LDLIBS  ?= -lm
MODEL_C := $(GEN)/forward_dynamics_motor.c
CTRL    := $(BUILD)/controller
PYSRC   := export.py $(wildcard $(ROOT)/runtime/*.py $(ROOT)/runtime/*/*.py $(ROOT)/runtime/*/*/*.py) \
           $(wildcard $(ROOT)/runtime/mpc_export_c/*)

.PHONY: all build run clean FORCE

all: run

build: $(OUT)

$(BUILD)/exported: $(PYSRC) $(GEN)/manifest.json
	$(PY) export.py --horizon $(HORIZON) --steps $(STEPS) --out $(BUILD)
	@touch $@

# the controller's own Makefile decides what to rebuild (it tracks its flags)
$(CTRL)/libmpc.a: $(BUILD)/exported FORCE
	$(MAKE) -s -C $(CTRL) CC=$(CC) CFLAGS="$(CFLAGS)" CPPFLAGS="$(CPPFLAGS)" libmpc.a

$(OUT): main.c $(CTRL)/libmpc.a $(MODEL_C) $(wildcard $(GEN)/*.h)
	$(CC) $(CPPFLAGS) $(CFLAGS) -I$(GEN) -I$(CTRL) -I$(BUILD) -o $@ main.c $(MODEL_C) $(CTRL)/libmpc.a $(LDLIBS)

run: $(OUT)
	$(OUT)

clean:
	rm -rf build
