# Build the embedding example against generated/homer's C (no CasADi needed): the header homer.h and the
# C files of the two functions it calls (one C file per generated function).
#   make                      -> ./homer_embed
#   make run                  -> build and evaluate at a sample state
#   make OUT=/tmp/homer_embed -> somewhere else (what tests/test_embed.py does)
GEN    ?= ../../generated/homer
OUT    ?= ./homer_embed
CC     := gcc
CFLAGS ?= -O2 -std=c99 -Wall -Werror=implicit-function-declaration
LDLIBS ?= -lm
SRCS   := $(GEN)/pd_control.c $(GEN)/forward_dynamics.c

.PHONY: all clean run

all: $(OUT)

$(OUT): main.c $(SRCS) $(wildcard $(GEN)/*.h)
	$(CC) $(CFLAGS) -I$(GEN) -o $@ main.c $(SRCS) $(LDLIBS)

# a sample state: q, qd (zero: on the constraint manifold), q1dd_r, e, ed, Kp, Kd, p (the defaults)
run: $(OUT)
	$(OUT) 0.1 -0.2 0.3 0.4 -1.0 2.0   0 0 0 0 0 0   0.01 0 0   0.02 -0.01 0.005   0 0 0 \
	  10 10 10   10 10 10 \
	  181.796185 15 32.7233133 0.190625 0.5 0.0635 0.1016 0.0762 0 2.0943951023931953 4.1887902047863905 \
	  0.08671 0.08672 0.74 7 24

clean:
	rm -f homer_embed
