"""`CalibrationFreeRobot`: a LeRobot `Robot` with nothing to calibrate or configure (a sim, or a robot that
calibrates itself, like the Go2 in sport mode)."""

from lerobot.robots.robot import Robot


class CalibrationFreeRobot(Robot):
    """`is_calibrated` is always True; `calibrate` and `configure` do nothing."""

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""
