# The default build: the built-in synthetic world of unstructured traffic.
# 10 recordings of 20 s at 10 Hz: 6 train, 2 validation, 2 test (explicit lists).
# Build your own drives with:  make dataset CONFIG=my_drives.yaml
build:
  name: bengaluru-synthetic
  workdir: work
  output: work/dataset
  seed: 0
  workers: 2
  threads_per_worker: 1

recordings:
  - synthetic:seed=1,frames=200
  - synthetic:seed=2,frames=200
  - synthetic:seed=3,frames=200
  - synthetic:seed=4,frames=200
  - synthetic:seed=5,frames=200
  - synthetic:seed=6,frames=200
  - synthetic:seed=7,frames=200
  - synthetic:seed=8,frames=200
  - synthetic:seed=9,frames=200
  - synthetic:seed=10,frames=200

splits:
  train: [synth-s0001, synth-s0002, synth-s0003, synth-s0004, synth-s0005, synth-s0006]
  validation: [synth-s0007, synth-s0008]
  test: [synth-s0009, synth-s0010]

ingest:
  fps: 10.0
