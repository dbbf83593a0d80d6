"""Algorithms that label driving video (tracking, odometry, depth, segmentation,
importance maps, trajectories). Nothing here knows about the stage DAG."""
