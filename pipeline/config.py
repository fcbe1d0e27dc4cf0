"""SafeAR configuration: one validated section per component, loaded from ``config.toml``.

Each component owns its config model next to its code (``pipeline/perception/disparity.py`` holds
``DisparityConfig`` and so on); this module only composes them and loads TOML. The repository's
``config.toml`` holds the embedded defaults, which equal the models' defaults (a test checks that);
``--config FILE`` overrides any subset of keys.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from pipeline.distance.capsule import DistanceConfig
from pipeline.distance.contact import ContactConfig
from pipeline.geometry.camera_calibration import CameraCalibrationConfig
from pipeline.perception.disparity import DisparityConfig
from pipeline.perception.preprocess import CameraConfig
from pipeline.perception.reconstruction import ReconstructionConfig
from pipeline.perception.segmentation import SegmentationConfig
from pipeline.registration.registration import RegistrationConfig
from pipeline.rendering.overlay import OverlayConfig
from pipeline.sim.config import SimConfig
from pipeline.sources.ros_common import RosConfig

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[1] / "config.toml"


class ServerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    host: str = "127.0.0.1"
    """Interface to bind; anything but loopback requires a token for state-changing actions."""
    port: int = 8000
    viser_port: int = 8091
    """Loopback port of the embedded viser server (reached through /viser on the public port)."""
    jpeg_quality: int = 80
    stale_ms: float = 200.0
    """The page shows NO DATA when the newest frame is older than this."""
    token: str = ""
    """Bearer token for state-changing endpoints; generated at start when empty and host is exposed."""
    source_process: bool = True
    """``safear serve`` and ``safear run`` render the simulator in a process of its own
    (``pipeline/sources/process.py``), so that its rendering does not compete with the pipeline for the GIL
    (measured on 2 cores: pipeline 51 -> 42 ms per frame beside the live simulator). Recordings are read
    in-process (``pipeline.sources.PROCESS_KINDS`` says why)."""


class StudyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    database_url: str = "sqlite:///safear_study.db"
    collision_threshold_m: float = 0.005
    collision_min_s: float = 1.0
    risk_m: float = 0.03


class IgtlConfig(BaseModel):
    """``[igtl]`` in config.toml: the OpenIGTLink server 3D Slicer connects to."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = False
    """Off by default; ``safear run`` / ``serve`` start the server when true."""
    host: str = "127.0.0.1"
    """Interface to listen on; "0.0.0.0" to let a Slicer on another machine connect."""
    port: int = 18944
    """OpenIGTLink's registered port (Slicer's default); 0 = any free port."""
    coordinates: Literal["LPS", "RAS"] = "LPS"
    """The anatomical convention SafeAR's frames (ECM and the pre-op model file's frame) are read in. Slicer's
    scene is RAS and OpenIGTLinkIF puts every received coordinate straight into it; "LPS" (Slicer's model
    files since 4.11) negates x and y of every transform, point, polydata and image on the wire, so a model
    Slicer saved (SPACE=LPS) arrives where Slicer had it; "RAS" sends coordinates unchanged (docs/slicer.md)."""
    overlay_image: bool = False
    """Also send the left eye's AR overlay as an IMAGE (RGB, 1 mm per pixel; ~0.7 MB per frame at 640x360)."""

    @field_validator("port")
    @classmethod
    def _port(cls, v: int) -> int:
        if not 0 <= v <= 65535:
            raise ValueError("must be 0..65535 (0 = any free port)")
        return v


class SafeARConfig(BaseModel):
    """The whole product's configuration (``config.toml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    camera: CameraConfig = CameraConfig()
    sim: SimConfig = SimConfig()
    disparity: DisparityConfig = DisparityConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    reconstruction: ReconstructionConfig = ReconstructionConfig()
    registration: RegistrationConfig = RegistrationConfig()
    distance: DistanceConfig = DistanceConfig()
    contact: ContactConfig = ContactConfig()
    overlay: OverlayConfig = OverlayConfig()
    server: ServerConfig = ServerConfig()
    study: StudyConfig = StudyConfig()
    ros: RosConfig = RosConfig()
    igtl: IgtlConfig = IgtlConfig()
    calibration: CameraCalibrationConfig = CameraCalibrationConfig()

    def updated(self, overrides: dict[str, Any]) -> "SafeARConfig":
        """A copy with ``{"section": {"key": value}}`` merged in and re-validated."""
        return SafeARConfig.model_validate(_deep_merge(self.model_dump(), overrides))


class ConfigError(ValueError):
    """A configuration file that cannot be read or does not validate; the message names the key."""


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> SafeARConfig:
    """Load the embedded defaults, then ``path`` (any subset of keys), then ``overrides``.

    Raises:
        ConfigError: unreadable file, or a key/value that does not validate (the message lists each one
            as ``section.key: problem``).
    """
    data: dict[str, Any] = _read_toml(DEFAULT_CONFIG_PATH) if DEFAULT_CONFIG_PATH.exists() else {}
    if path is not None:
        data = _deep_merge(data, _read_toml(Path(path)))
    if overrides:
        data = _deep_merge(data, overrides)
    try:
        return SafeARConfig.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
        )
        where = f" in {path}" if path else ""
        raise ConfigError(f"invalid configuration{where}: {problems}") from exc
