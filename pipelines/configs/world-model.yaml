# The world-model dataset (#22): 50 synthetic drives of 20 s at 10 Hz = 10,000 frames,
# 40 train / 5 validation / 5 test (whole drives, stratified by stops), seeds 101-150 so no drive repeats the
# default build's. The ego stops for pedestrians and standing vehicles, swerves around
# parked ones and slows for bends and potholes; the frame rows' `cause` column says why,
# and the world model's evaluation splits its test windows by it.
# Build and train with:  make world-model
build:
  name: bengaluru-synthetic-world-model
  workdir: work
  output: work/world-model/dataset
  seed: 0
  workers: 2
  threads_per_worker: 1

recordings:
  - synthetic:seed=101,frames=200
  - synthetic:seed=102,frames=200
  - synthetic:seed=103,frames=200
  - synthetic:seed=104,frames=200
  - synthetic:seed=105,frames=200
  - synthetic:seed=106,frames=200
  - synthetic:seed=107,frames=200
  - synthetic:seed=108,frames=200
  - synthetic:seed=109,frames=200
  - synthetic:seed=110,frames=200
  - synthetic:seed=111,frames=200
  - synthetic:seed=112,frames=200
  - synthetic:seed=113,frames=200
  - synthetic:seed=114,frames=200
  - synthetic:seed=115,frames=200
  - synthetic:seed=116,frames=200
  - synthetic:seed=117,frames=200
  - synthetic:seed=118,frames=200
  - synthetic:seed=119,frames=200
  - synthetic:seed=120,frames=200
  - synthetic:seed=121,frames=200
  - synthetic:seed=122,frames=200
  - synthetic:seed=123,frames=200
  - synthetic:seed=124,frames=200
  - synthetic:seed=125,frames=200
  - synthetic:seed=126,frames=200
  - synthetic:seed=127,frames=200
  - synthetic:seed=128,frames=200
  - synthetic:seed=129,frames=200
  - synthetic:seed=130,frames=200
  - synthetic:seed=131,frames=200
  - synthetic:seed=132,frames=200
  - synthetic:seed=133,frames=200
  - synthetic:seed=134,frames=200
  - synthetic:seed=135,frames=200
  - synthetic:seed=136,frames=200
  - synthetic:seed=137,frames=200
  - synthetic:seed=138,frames=200
  - synthetic:seed=139,frames=200
  - synthetic:seed=140,frames=200
  - synthetic:seed=141,frames=200
  - synthetic:seed=142,frames=200
  - synthetic:seed=143,frames=200
  - synthetic:seed=144,frames=200
  - synthetic:seed=145,frames=200
  - synthetic:seed=146,frames=200
  - synthetic:seed=147,frames=200
  - synthetic:seed=148,frames=200
  - synthetic:seed=149,frames=200
  - synthetic:seed=150,frames=200

# Splits of whole drives, stratified by the stops ahead (18 of the 50 drives stop for a visible
# cause; test_world_model_config checks this): test holds 3 of them (s0134 for a vehicle, s0136 and
# s0143 for a pedestrian), validation 2, train 13. The first split (test s0146-s0150) happened to have
# no stop, so the world model's stop-for-a-visible-cause figure could not be measured on it.
splits:
  train: [synth-s0101, synth-s0102, synth-s0103, synth-s0104, synth-s0105, synth-s0106, synth-s0107, synth-s0108, synth-s0109, synth-s0110, synth-s0111, synth-s0112, synth-s0113, synth-s0114, synth-s0115, synth-s0116, synth-s0117, synth-s0118, synth-s0119, synth-s0120, synth-s0121, synth-s0122, synth-s0123, synth-s0124, synth-s0125, synth-s0126, synth-s0127, synth-s0128, synth-s0130, synth-s0131, synth-s0132, synth-s0133, synth-s0137, synth-s0138, synth-s0139, synth-s0140, synth-s0145, synth-s0148, synth-s0149, synth-s0150]
  validation: [synth-s0129, synth-s0135, synth-s0141, synth-s0142, synth-s0144]
  test: [synth-s0134, synth-s0136, synth-s0143, synth-s0146, synth-s0147]

ingest:
  fps: 10.0

# The world's own instance labels, whatever checkpoints work/models holds: in auto mode a
# segmenter checkpoint on disk would win over source labels and cost ~0.2 s per frame (~35 min
# over 10,000 frames), and the dataset would depend on what this machine happened to train.
segmentation:
  mode: source
