# Real recordings with ground truth, read from ../shared/data (kept outside the repo; several
# carry non-commercial licences, so a dataset built from them is for your own measurements,
# not for publishing). From the repo root:
#   make dataset CONFIG=pipelines/configs/real-sample.yaml
# KITTI 06 (frames 0-50, 10 Hz, grey) and CamVid's train drives train; CamVid's val drive
# validates; the Cityscapes frame is the test split. CamVid's train frames are 1 Hz stills of
# their drives, so they add image tokens and labels but no trajectories; KITTI 06 gives the
# trajectories (few: 5 s of driving), hence the small floor of K below.
build:
  name: d3nav-real-sample
  workdir: work/real-sample
  output: work/real-sample/dataset
  seed: 0
  workers: 2
  threads_per_worker: 1

recordings:
  - kitti:../shared/data/kitti06?id=kitti06
  - camvid:../shared/data/camvid?split=train&seq=0001TP
  - camvid:../shared/data/camvid?split=train&seq=0006R0
  - camvid:../shared/data/camvid?split=train&seq=0016E5
  - camvid:../shared/data/camvid?split=val&seq=0016E5
  - cityscapes:../shared/data/cityscapes_sample?split=val&id=cityscapes_val

splits:
  train: [kitti06, camvid_train_0001TP, camvid_train_0006R0, camvid_train_0016E5]
  validation: [camvid_val_0016E5]
  test: [cityscapes_val]

ingest:
  fps: 10.0
