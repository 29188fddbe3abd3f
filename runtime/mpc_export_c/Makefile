# Exported MPC controller (eomc runtime.mpc_export); needs only a C99 compiler, libc, libm.
#   make              -> libmpc.a (link it with -lm; include mpc.h)
#   make mpc_replay   -> replay tool (reads steps from stdin; counts allocations; GNU ld)
#   make CPPFLAGS=-DMPC_PROFILE ...   -> the same with per-step phase times in mpc_info
ifeq ($(origin CC),default)
CC := gcc
endif
CFLAGS ?= -O3 -std=c99 -Wall
OSQP_INC := -Iosqp/inc/public -Iosqp/inc/private -Iosqp
SRCS := mpc.c mpc_stage.c $(wildcard osqp/src/*.c) osqp/mpc_qp_workspace.c
OBJS := $(SRCS:.c=.o)
HDRS := mpc.h mpc_data.h mpc_stage.h $(wildcard osqp/*.h osqp/inc/*/*.h)

.PHONY: all clean
all: libmpc.a

# The objects depend on the flags they were compiled with: other flags, a new build.
FLAGS_STAMP := .build-flags
BUILD_FLAGS := $(subst ','\'',$(CC) $(CPPFLAGS) $(CFLAGS))
$(shell printf '%s\n' '$(BUILD_FLAGS)' | cmp -s - $(FLAGS_STAMP) || \
        printf '%s\n' '$(BUILD_FLAGS)' > $(FLAGS_STAMP))

# OSQP's own sources: two known -Wall findings of theirs (an &&/|| without parentheses,
# helpers the embedded build does not use) are silenced so that -Werror judges our code.
OSQP_QUIET := -Wno-parentheses -Wno-unused-function

%.o: %.c $(HDRS) $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) -I. $(OSQP_INC) -c $< -o $@

osqp/%.o: osqp/%.c $(HDRS) $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) $(OSQP_QUIET) -I. $(OSQP_INC) -c $< -o $@

libmpc.a: $(OBJS)
	ar rcs $@ $^

mpc_replay: mpc_replay.c mpc.h libmpc.a $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) -I. -o $@ mpc_replay.c libmpc.a -lm \
	  -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=aligned_alloc,--wrap=posix_memalign

clean:
	rm -f $(OBJS) libmpc.a mpc_replay $(FLAGS_STAMP)
