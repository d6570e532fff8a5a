# The README's two commands are `make demo` and `make test`. Each creates .venv when missing and
# installs the project (editable) with what it needs; a second run skips what is already done.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-test
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: demo test lint bench clean suitesparse firmware firmware-cross firmware-compilers firmware-arduino firmware-arduino-build chromium

# The car's firmware (firmware/, C99). The host library the emulator loads is built on first
# use by firmware_sim.cbuild (`make firmware` builds it now); firmware-cross compiles the core
# with a stub HAL for the two boards, -Werror, as part of `make test`.
FW_SRC   := firmware/fw.c firmware/frame.c firmware/sha256.c firmware/stub/main.c
FW_FLAGS := -Os -std=c99 -Wall -Wextra -Werror -ffunction-sections -fdata-sections -Wl,--gc-sections
FW_OUT   := build/firmware

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python suitesparse
	$(BIN)/python -m pip install --quiet -e '.[test,cluster]'
	$(BIN)/python -m pip install --quiet -e '.[cholmod]' || \
	  echo "scikit-sparse did not build: the Poisson solver falls back to its other backends"
	touch $@

# CHOLMOD (SuiteSparse) for the Poisson solves: scikit-sparse has no wheel and builds against
# Debian's libsuitesparse-dev (5.x, hence scikit-sparse < 0.5); optional, see docs/numerics.md.
suitesparse:
	@test -f /usr/include/suitesparse/cholmod.h || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsuitesparse-dev) || \
	  echo "libsuitesparse-dev not installed: the Poisson solver falls back to its other backends"

$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,cluster,bench]'
	touch $@

demo: $(STAMP)
	$(BIN)/groundstation demo --out report

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports

# The live view's acceptance tests drive Debian's chromium (headless) with Playwright.
CHROMIUM := $(shell command -v chromium 2>/dev/null)

chromium:
ifeq ($(CHROMIUM),)
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium
endif

# CPU-bound tests with no real-time part (tests/planning, the C-vs-Python firmware sessions, the
# log cut at every byte, bench-discovery's process pool and Dask cluster): they run on the second
# core while the linters, the cross-compiles and the package checks run (and fill numba's cache
# for the rest); the rest of the suite runs after, alone, as its real-time tests need. Both must
# pass.
BESIDE := tests/planning tests/firmware/test_differential.py tests/io/test_log_cuts.py \
  tests/commands/test_bench_discovery.py

test: $(STAMP)
	@mkdir -p build
	@$(BIN)/python -m pytest $(BESIDE) > build/pytest-beside.log 2>&1 & p=$$!; \
	  $(MAKE) --no-print-directory lint firmware-cross chromium; l=$$?; \
	  wait $$p; s=$$?; echo "--- $(BESIDE) (beside the linters):"; cat build/pytest-beside.log; \
	  [ $$l -eq 0 ] && [ $$s -eq 0 ]
	$(BIN)/python -m pytest $(addprefix --ignore=,$(BESIDE))

firmware: $(STAMP)
	$(BIN)/python -m firmware_sim.cbuild

firmware-arduino:
	mkdir -p build/arduino/car
	cp firmware/examples/arduino/car/car.ino firmware/fw.c firmware/frame.c firmware/sha256.c \
	  firmware/fw.h firmware/frame.h firmware/sha256.h firmware/hal.h firmware/ring.h build/arduino/car/

# the sketch compiled and linked against Debian's Arduino core, without the IDE (car.hex)
firmware-arduino-build: firmware-arduino
	@test -d /usr/share/arduino/hardware/arduino/avr || (apt-get update && apt-get install -y arduino-core-avr)
	sh firmware/examples/arduino/build.sh build/arduino/out

firmware-compilers:
	@command -v arm-none-eabi-gcc >/dev/null && command -v avr-gcc >/dev/null || \
	  (apt-get update && apt-get install -y gcc-arm-none-eabi libnewlib-arm-none-eabi gcc-avr avr-libc)

firmware-cross: firmware-compilers
	mkdir -p $(FW_OUT)
	arm-none-eabi-gcc -mcpu=cortex-m4 -mthumb --specs=nano.specs --specs=nosys.specs $(FW_FLAGS) \
	  $(FW_SRC) -o $(FW_OUT)/cortex-m4.elf
	avr-gcc -mmcu=atmega328p $(FW_FLAGS) $(FW_SRC) -o $(FW_OUT)/atmega328p.elf
	arm-none-eabi-size $(FW_OUT)/cortex-m4.elf
	avr-size $(FW_OUT)/atmega328p.elf

bench: $(BENCH_STAMP)
	$(BIN)/python -m benchmarks --out docs/benchmarks.md

clean:
	rm -rf build *.egg-info .pytest_cache .mypy_cache .ruff_cache report out
