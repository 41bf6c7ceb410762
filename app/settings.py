"""Service settings: environment variables with the ``HYBRIDCAL_`` prefix, overridden by CLI flags.

Everything binds to loopback by default; CORS is closed unless origins are listed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HYBRIDCAL_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    viewer_port: int = Field(8080, ge=0, le=65535)  # 0: no 3D viewer (tests)
    data_dir: Path = Path("data")
    db: Path | None = None  # SQLite file; default DATA_DIR/hybridcal.sqlite3
    database_url: str | None = None  # e.g. postgresql+psycopg://user:pw@db/hybridcal (wins over db)
    sim: bool = False
    robot_id: str = "or-1"
    # The board on the platform (contract §1/§7 ``pattern``, e.g. a ChArUco board's
    # {"type": "charuco", "dictionary": "DICT_5X5_100", "rows": 8, "cols": 11, "square_mm": 8,
    # "marker_mm": 6}); None: the shipped robot's chessboard. The simulator renders it, captures
    # and tracking measure it, and new sessions' robot description carries it.
    pattern: dict[str, Any] | None = None
    # Simulator only: "hands" over a ChArUco board, polygons [[x, y], ...] in board mm (platform
    # frame), drawn on the board in both images, so captures and tracking see a partly covered board.
    sim_occluders: list[list[Annotated[list[float], Field(min_length=2, max_length=2)]]] = []
    # Simulator only: the simulated arm's kinematic errors and backlash, a scale on issue 12's
    # magnitudes (joint zeros 0.5°, axes 0.2° and 1 mm, backlash 0.1° / 0.01 mm; 0: a perfect arm).
    # The default is the largest that keeps a 30-pose calibration under calibration_max_error_mm
    # and the camera–kinematics consistency under 2 mm with margin (docs/motion.md, "The simulator").
    sim_arm_errors: float = Field(0.1, ge=0)
    tick_hz: float = Field(50.0, gt=0, le=1000)  # supervisor tick rate
    # "stepped" (--sim only; the in-process tests): the simulator's robot, camera, tracking and
    # supervisor advance together in fixed steps of their own clock, so no pose can go stale
    # because the machine is busy; while the robot moves, up to ``stepped_speedup`` × real time.
    clock: Literal["real", "stepped"] = "real"
    stepped_speedup: float = Field(1.0, ge=1.0, le=20.0)
    cors_origins: list[str] = []
    max_upload_bytes: int = 16 * 1024 * 1024
    max_model_bytes: int = 64 * 1024 * 1024  # a bone model's mesh file (POST /models)
    calibration_max_age_h: float = Field(12.0, gt=0)
    calibration_max_error_mm: float = Field(0.5, gt=0)  # mean |t_c − t_m| after calibration
    # The physical devices (without sim; docs/hardware.md): the robot controller's serial port
    # (e.g. /dev/ttyUSB0) and its adapter config (None: the shipped ER-4u defaults), the camera
    # source (calib_core.vision.tracking.open_source: "device:0,1", "device:0" side by side,
    # "folder:PATH") and its stereo calibration file.
    robot_serial: str | None = None
    robot_config: Path | None = None
    camera_source: str | None = None
    stereo_calibration: Path | None = None
    robot_heartbeat_timeout_s: float = Field(1.0, gt=0, le=10)  # the controller silent longer: fault
    # The OpenIGTLink bridge to 3D Slicer / PLUS (app/igtl, docs/slicer.md): off unless a port is
    # given (18944 is the protocol's usual; 0: one the system picks, the tests'); loopback by default.
    igtl_port: int | None = Field(None, ge=0, le=65535)
    igtl_host: str = "127.0.0.1"

    @property
    def url(self) -> str:
        if self.database_url:
            return self.database_url
        path = self.db if self.db is not None else self.data_dir / "hybridcal.sqlite3"
        return f"sqlite:///{Path(path).resolve()}"
