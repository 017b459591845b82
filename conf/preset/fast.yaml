# @package _global_
# The default preset: tuned to learn fast on a 2-core CPU (scripts/bench_train.py measures it).
preset: fast
