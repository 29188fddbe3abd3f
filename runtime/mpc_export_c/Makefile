# Exported MPC controller (eomc runtime.mpc_export); needs only a C99 compiler, libc, libm.
#   make              -> libmpc.a (link it with -lm; include mpc.h)
#   make mpc_replay   -> replay tool (reads steps from stdin; counts allocations; GNU ld)
CC     ?= gcc
CFLAGS ?= -O3 -std=c99 -Wall
OSQP_INC := -Iosqp/inc/public -Iosqp/inc/private -Iosqp
SRCS := mpc.c mpc_stage.c $(wildcard osqp/src/*.c) osqp/mpc_qp_workspace.c
OBJS := $(SRCS:.c=.o)
HDRS := mpc.h mpc_data.h mpc_stage.h $(wildcard osqp/*.h osqp/inc/*/*.h)

.PHONY: all clean
all: libmpc.a

# OSQP's own sources: two known -Wall findings of theirs (an &&/|| without parentheses,
# helpers the embedded build does not use) are silenced so that -Werror judges our code.
OSQP_QUIET := -Wno-parentheses -Wno-unused-function

%.o: %.c $(HDRS)
	$(CC) $(CFLAGS) -I. $(OSQP_INC) -c $< -o $@

osqp/%.o: osqp/%.c $(HDRS)
	$(CC) $(CFLAGS) $(OSQP_QUIET) -I. $(OSQP_INC) -c $< -o $@

libmpc.a: $(OBJS)
	ar rcs $@ $^

mpc_replay: mpc_replay.c mpc.h libmpc.a
	$(CC) $(CFLAGS) -I. -o $@ mpc_replay.c libmpc.a -lm \
	  -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc

clean:
	rm -f $(OBJS) libmpc.a mpc_replay
