"""Image trackers (eye, pupil) and camera calibration. Nothing here imports the simulator."""
