"""``python -m jaxcal.calibrate``: the camera of photos, a folder or a video (the pipeline:
:mod:`jaxcal.calibration.calibrate`)."""

if __name__ == "__main__":
    from jaxcal.calibration.calibrate import main

    raise SystemExit(main())
