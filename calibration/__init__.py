"""Camera intrinsics and rig extrinsics calibration from images.

``boards``      ChArUco / checkerboard targets: geometry, printable image, detection
``views``       view plan for a calibration sequence (coverage + tilt)
``simulate``    rendered calibration sequences (rendering.Renderer.render_board)
``intrinsics``  cv2.calibrateCameraExtended with outlier views, OpenCV YAML output
``extrinsics``  each camera's T_b_c from a fixed board (joint least squares)
``report``      pose error with true / estimated / nominal calibration
``config``      ``configs/calibration.toml`` loader
"""
