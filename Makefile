# carry_follower: set-up, tests, demo.  Everything lives in .venv/ (Python
# 3.11+, no ROS needed: ROS 2 Jazzy comes from PyPI wheels) and install/
# (the colcon-built ament prefix that run_scenario and ros2-run-style
# resolution use).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.carry_follower-setup
OUT    ?= out

# Every Python process of a target (pytest workers, node processes, command
# lines) compiles this package's modules once and then reuses the bytecode,
# kept in .venv/pycache, out of the source tree: also where
# PYTHONDONTWRITEBYTECODE is set to keep trees clean (it is on some
# machines; without bytecode each process compiled every module it
# imported again, and pytest its rewritten test modules: 3 s of CPU per
# collection).
export PYTHONPYCACHEPREFIX ?= $(abspath $(VENV))/pycache
unexport PYTHONDONTWRITEBYTECODE

.PHONY: setup test demo reproduce evaluate falsify bench robustness process-faults two-hosts clean
.DEFAULT_GOAL := demo

$(STAMP): requirements.txt requirements-dev.txt setup.py setup.cfg package.xml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ needed, found " + sys.version.split()[0]'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt
	$(PY) -m pip install --quiet --no-deps -e .
	$(PY) -m carry_follower.tools.build_workspace --install-base install
	@# The package's bytecode, and the tests' as pytest rewrites them, once
	@# here: a first make test otherwise had every process it starts
	@# compile the same modules at once (208 s in a fresh clone, 190 s
	@# with this step, 187 s for a second run in the same clone).
	$(PY) -m compileall -q carry_follower install
	-@$(PY) -m pytest --collect-only -q -p no:cacheprovider > /dev/null 2>&1
	@touch $(STAMP)

setup: $(STAMP)

# Tests run on pytest-xdist workers (each with its own ROS domains, see
# test/domains.py); TEST_WORKERS=0 runs them in one process.  A module's
# tests go to one worker (loadfile), so its module-scoped fixtures (the
# reproduction, the recorded lockstep bag) run once.  (loadgroup's
# xdist_group marks are ignored under pytest 9.2 with xdist 3.8: xdist
# renames items through an attribute pytest 9 no longer reads.)
TEST_WORKERS ?= auto
# The wall-clock pass runs beside the parallel one where this machine lets
# a process take a real-time policy (CAP_SYS_NICE): pytest and every
# process it starts on SCHED_RR priority 10, the parallel pass at nice 19,
# so the parallel tests only take the CPU the wall-clock ones leave (the
# tests' ROS domains split 1-80 / 81-100).  Round-robin, not FIFO: a
# thread that spins hands the core on to the other threads of its
# priority after its time slice (on SCHED_FIFO, two Fast DDS threads
# spinning at start-up held both cores from every other process for 15
# minutes).  Its output is printed when both are done.  Elsewhere, or
# with TEST_SIDE_BY_SIDE=0, one after the other.
TEST_SIDE_BY_SIDE ?= auto
# Both passes share one colcon-built test workspace (the first to need it
# builds it, under a lock), in a directory removed at the end.
# The wall time printed at the end is the two passes' (set-up excluded),
# with the CPU time they used (every process they started and reaped) and
# how fast the machine was meanwhile: benchmarks/machine_speed.py times a
# fixed piece of the suite's work every 5 s beside them (on this shared
# host the same work costs up to 1.8 times more CPU in some seconds than
# in others; docs/testing.md).
# numpy's OpenBLAS on one thread, as in the node processes
# (carry_follower/nodes/__init__.py): the workers already fill the cores.
test: export OPENBLAS_NUM_THREADS ?= 1
test: $(STAMP)
	@t0=$$(date +%s.%N); mkdir -p $(OUT); \
	export CARRY_FOLLOWER_TEST_WS_ROOT=$$(mktemp -d); \
	rm -f $(OUT)/machine_speed.txt; \
	$(PY) benchmarks/machine_speed.py --every 5 --log $(OUT)/machine_speed.txt & spid=$$!; \
	if [ "$(TEST_SIDE_BY_SIDE)" != 0 ] && chrt -r 10 true 2>/dev/null; then \
	  echo "make test: the wall-clock tests on SCHED_RR beside the parallel pass"; \
	  CARRY_FOLLOWER_TEST_DOMAINS=81-100 chrt -r 10 \
	    $(PY) -m pytest -n 0 -m wallclock > $(OUT)/test_wallclock.log 2>&1 & wpid=$$!; \
	  CARRY_FOLLOWER_TEST_DOMAINS=1-80 nice -n 19 \
	    $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not wallclock"; prc=$$?; \
	  wait $$wpid; wrc=$$?; \
	  echo "make test: the wall-clock pass ($(OUT)/test_wallclock.log):"; \
	  cat $(OUT)/test_wallclock.log; \
	  rc=$$(( prc != 0 || wrc != 0 )); \
	else \
	  $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not wallclock" && \
	  $(PY) -m pytest -n 0 -m wallclock; rc=$$?; \
	fi; \
	t1=$$(date +%s.%N); times > $(OUT)/test_times.txt; \
	kill $$spid 2>/dev/null; wait $$spid; rm -rf "$$CARRY_FOLLOWER_TEST_WS_ROOT"; \
	cpu=$$(awk 'NR == 2 { split($$0, f, /[ms ]+/); printf "%.0f", 60 * f[1] + f[2] + 60 * f[3] + f[4] }' $(OUT)/test_times.txt); \
	echo "make test: $$(awk "BEGIN { printf \"%.1f\", $$t1 - $$t0 }") s wall, $$cpu s of CPU, load average $$(cut -d' ' -f1-3 /proc/loadavg) at the end"; \
	$(PY) benchmarks/machine_speed.py --summary $(OUT)/machine_speed.txt | sed 's/^/make test: /'; \
	exit $$rc

demo: $(STAMP)
	rm -rf $(OUT)/demo_bag $(OUT)/demo_plots
	$(PY) -m carry_follower.tools.run_scenario --mode lockstep \
	    --scenario s_curve --dmin 0.45 --dmax 0.55 --compare-paper \
	    --record $(OUT)/demo_bag --summary-json $(OUT)/demo_summary.json \
	    --plots $(OUT)/demo_plots
	@echo "demo: bag $(OUT)/demo_bag, summary $(OUT)/demo_summary.json, plots $(OUT)/demo_plots/"

reproduce: $(STAMP)
	$(PY) -m carry_follower.reproduce --out $(OUT)/reproduction

robustness: $(STAMP)
	$(PY) -m carry_follower.tools.robustness --json $(OUT)/robustness.json

evaluate: $(STAMP)
	$(PY) -m carry_follower.evaluate --random 200 --mismatch --out $(OUT)/evaluation

bench: $(STAMP)
	$(PY) benchmarks/bench_step.py
	$(PY) benchmarks/bench_realtime.py --configs 20hz,100hz,20hz-fifo,100hz-fifo --duration 60

process-faults: $(STAMP)
	$(PY) -m carry_follower.tools.process_faults --runs 6 --compare

two-hosts: $(STAMP)
	$(PY) -m carry_follower.tools.two_hosts --scenario straight

clean:
	rm -rf build install log $(OUT) $(STAMP)

# Adversarial leader drives against the shipped follower (docs/adversary.md).
falsify: $(STAMP)
	$(PY) -m carry_follower.falsify --dmin 0.45 --dmax 0.55 --budget 2000 \
	    --seed 1 --out $(OUT)/falsify --summary-json $(OUT)/falsify/summary.json
