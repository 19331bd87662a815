"""Camera calibration workflow: boards, calibration, reports.

- :mod:`calib.boards`: ``--board`` specs (chessboard / ChArUco), geometry, the
  printed image, detection with view-sized sub-pixel windows.
- :mod:`calib.calibrate`: OpenCV calibration (plumb_bob, rational, fisheye),
  per-view RMS, outlier-view and outlier-corner rejection, intrinsic covariance
  and the projection-uncertainty map.
- :mod:`calib.report`: ``report.json``, ``report.md`` and PNG plots.
- :mod:`calib.cli`: ``orthopose calibrate``, ``orthopose board``,
  ``orthopose render-board`` (views rendered by :mod:`render.board`).
"""
