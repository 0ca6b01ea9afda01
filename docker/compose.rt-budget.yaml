# The core's real-time budget on a cgroup v1 kernel with real-time group scheduling (the file
# /sys/fs/cgroup/cpu/cpu.rt_runtime_us exists): there a container gets no SCHED_FIFO time at all unless it is
# given some, and dockerd must have been started with a budget for its containers (dockerd --cpu-rt-runtime=950000;
# scripts/engine.sh starts it so). Add it to every command:
#   docker compose -f docker/compose.yaml -f docker/compose.rt-budget.yaml up -d
# The core may then spend up to half of each second of a CPU at real-time priority (the emulator 0.3 s); past that the kernel throttles
# it (a loop that stopped sleeping can never lock the machine). Not needed on cgroup v2 engines.
services:
  core:
    cpu_rt_runtime: 500000   # microseconds per period
    cpu_rt_period: 1000000
  emulator:                  # the emulated board (docker/compose.yaml); the two together within dockerd's 950000
    cpu_rt_runtime: 300000
    cpu_rt_period: 1000000
