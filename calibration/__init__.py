"""Camera intrinsics and rig extrinsics calibration from images."""
