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

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.distance.capsule import DistanceConfig
from pipeline.distance.contact import ContactConfig
from pipeline.distance.instruments import InstrumentsConfig
from pipeline.distance.fixture import HapticsConfig
from pipeline.geometry.camera_calibration import CameraCalibrationConfig
from pipeline.perception.device import RuntimeConfig
from pipeline.perception.disparity import DisparityConfig
from pipeline.perception.preprocess import CameraConfig
from pipeline.perception.reconstruction import ReconstructionConfig
from pipeline.perception.segmentation import SegmentationConfig
from pipeline.registration.registration import RegistrationConfig
from pipeline.rendering.overlay import OverlayConfig
from pipeline.sim.config import SimConfig
from pipeline.sources.ros.config import RosConfig

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[1] / "config.toml"

SECRET = {"secret": True}
"""Field marker (``Field(..., json_schema_extra=SECRET)``) of a config value that may carry a credential
(tokens, database URLs with passwords). ``config_snapshot`` / ``redact_secrets`` hide every marked field."""
REDACTED = "<redacted>"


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
    token: str = Field("", json_schema_extra={"secret": True})
    """Operator token (every action); generated at start when empty and host is exposed (docs/console.md,
    "Access model")."""
    viewer_token: str = Field("", json_schema_extra={"secret": True})
    """Viewer token (pages, video, telemetry, 3D scene; no study data, no actions); exposed bind only;
    generated at start when empty and host is exposed."""
    coordinator_token: str = Field("", json_schema_extra={"secret": True})
    """Study coordinator token (what a viewer sees, plus study data, SUS and remote logging); generated at
    start when empty and host is exposed."""
    session_ttl_s: float = 43200.0
    """Lifetime of a login session cookie, s (12 h: one operating day)."""
    ssl_certfile: str = ""
    """TLS certificate (PEM) for uvicorn; with ``ssl_keyfile`` the console serves HTTPS/WSS."""
    ssl_keyfile: str = ""
    """TLS private key (PEM) matching ``ssl_certfile``."""
    max_connections: int = 200
    """Open connections in total (uvicorn ``limit_concurrency``; more answer 503)."""
    max_connections_per_client: int = 48
    """Open TCP connections from one client address; more are closed at once."""
    connection_rate_per_client: float = 20.0
    """New TCP connections per second from one client address (bursts of twice that); faster ones are
    closed at once (a page load opens about 10; a flood of 400 a second would starve every viewer)."""
    max_ws_per_client: int = 16
    """Open WebSockets (video, telemetry, 3D) from one client address; more are refused (429) before accept."""
    present: Literal["every_frame", "perceived"] = "every_frame"
    """What ``safear serve`` publishes: "every_frame" presents every camera frame (rectify, this frame's
    kinematics against the newest registration and vessel cloud, contact monitor, overlays: ``Pipeline.present``)
    while stages 2-5 run on a thread of their own on the newest frame whenever it is free
    (``server/console/present.py``); a frame whose registration is older than ``[overlay] stale_after_s`` shows
    NO DATA (``REGISTRATION_STALE``). "perceived": every stage on each published frame (with ``overlap``).
    ``safear run`` and ``safear bench`` always run every stage per frame."""
    overlap: bool = True
    """``present = "perceived"`` only: ``safear serve`` overlaps stages 1-4 of the next frame with stages 5-7, encoding and publishing of this
    one on a second thread (``server/console/overlap.py``; never more than one frame between the halves, so no frame
    of added latency; docs/console.md "Latency budget"); false runs each frame start to end."""
    source_process: bool = True
    """``safear serve`` and ``safear run`` render the simulator in a process of its own
    (``pipeline/sources/process.py``), so that its rendering does not compete with the pipeline for the GIL
    (measured on 2 cores: pipeline 51 -> 42 ms per frame beside the live simulator). Recordings are read
    in-process (``pipeline.sources.process.PROCESS_KINDS`` says why)."""


class StudyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    database_url: str = Field("sqlite:///safear_study.db", json_schema_extra={"secret": True})
    """SQLAlchemy URL of the study store (a PostgreSQL URL carries its password: secret)."""
    collision_threshold_m: float = 0.005
    collision_min_s: float = 1.0
    # The risk area is ``[overlay] risk_m`` (one definition: the gauges' RA and the study's D_mean use it).

    @model_validator(mode="before")
    @classmethod
    def _moved_keys(cls, data: Any) -> Any:
        if isinstance(data, dict) and "risk_m" in data:
            raise ValueError("risk_m is set once, as [overlay] risk_m (the gauges' risk area, which the study's "
                             "metrics use too); remove it from [study]")
        return data


class LabelsConfig(BaseModel):
    """``[labels]``: the console's label tool, fine-tuning and model registry (docs/labelling.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    root: str = "labels"
    """Label set folder (images/, masks/, meta/; relative paths from the working directory)."""
    models: str = "models/segmenters"
    """Model registry folder: one folder per fine-tune with its label set, command, log and figures."""
    apply_active: bool = True
    """At start, put the model last "used" (MODELS/active.json) back in use; false = the configured segmenter."""
    min_labels: int = 2
    """Fewest labelled frames a fine-tune starts with."""
    epochs: int = 8
    """Fine-tune epochs (``seg train --epochs``; each ``patches_per_epoch`` patches, then validation)."""
    patches_per_epoch: int = 64
    batch: int = 16
    crops_per_image: int = 8
    patch: int = 128
    lr: float = 0.003
    val_fraction: float = 0.2
    """Latest labelled frames held back for the validation Dice (with 3 or more labels; at least one frame)."""
    threads: int = 1
    """Torch threads of the fine-tune process (it runs at lower priority, beside the live loop)."""
    device: str = ""
    """``seg train --device`` of the fine-tune: "" = CUDA when present, else CPU."""
    pool_frames: int = 48
    """Frames kept for "suggest" (the most unlike each other of those the console has shown)."""
    pool_every_s: float = Field(default=0.5, ge=0.0)
    """Once the pool is full, a shown frame is weighed against it at most this often, s (0 = every frame):
    consecutive camera frames are near duplicates, and weighing every one cost ~10 % of the console's CPU."""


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
    runtime: RuntimeConfig = RuntimeConfig()
    camera: CameraConfig = CameraConfig()
    sim: SimConfig = SimConfig()
    disparity: DisparityConfig = DisparityConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    reconstruction: ReconstructionConfig = ReconstructionConfig()
    registration: RegistrationConfig = RegistrationConfig()
    distance: DistanceConfig = DistanceConfig()
    contact: ContactConfig = ContactConfig()
    instruments: InstrumentsConfig = InstrumentsConfig()
    haptics: HapticsConfig = HapticsConfig()
    overlay: OverlayConfig = OverlayConfig()
    server: ServerConfig = ServerConfig()
    study: StudyConfig = StudyConfig()
    ros: RosConfig = RosConfig()
    igtl: IgtlConfig = IgtlConfig()
    labels: LabelsConfig = LabelsConfig()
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


# ---------------------------------------------------------------------------------------- secrets


def secret_paths(model: type[BaseModel] | None = None) -> frozenset[tuple[str, ...]]:
    """The key paths (e.g. ``("study", "database_url")``) of every field marked ``SECRET``, recursively."""
    model = SafeARConfig if model is None else model
    out: set[tuple[str, ...]] = set()
    for name, info in model.model_fields.items():
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
        if extra.get("secret"):
            out.add((name,))
        sub = info.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            out.update((name, *p) for p in secret_paths(sub))
    return frozenset(out)


SECRET_KEY_WORDS = ("token", "password", "secret", "passwd", "api_key", "private_key")
"""A key whose name holds one of these words carries a credential wherever it sits (a remote client's
snapshot need not have SafeARConfig's shape)."""


def redact_secrets(snapshot: Any, model: type[BaseModel] | None = None) -> Any:
    """A copy of JSON-like data with every secret redacted: the one rule for config snapshots, whoever made
    them (the console, the demo, a remote client), and for what the server emits.

    A value is secret when its key is a ``SECRET``-marked field of ``model`` (default ``SafeARConfig``) or
    names a credential (``SECRET_KEY_WORDS``). A secret that is a URL keeps everything but its password
    (``postgresql://u:<redacted>@host/db``: which database a session used stays known; a URL without a
    password is no secret); any other secret becomes ``REDACTED``. The password of a URL is redacted wherever
    the URL sits. Empty values stay empty."""
    marked = {path[-1] for path in secret_paths(model)}

    def is_secret(key: Any) -> bool:
        return isinstance(key, str) and (key in marked or any(w in key.lower() for w in SECRET_KEY_WORDS))

    def scrub(node: Any, depth: int) -> Any:
        if depth > 64:  # bounded: stored snapshots are depth-checked at the API, old ones may not be
            return REDACTED
        if isinstance(node, dict):
            out = {}
            for key, value in node.items():
                if is_secret(key) and value not in (None, ""):
                    out[key] = redact_url(value) if _is_url(value) else REDACTED
                else:
                    out[key] = scrub(value, depth + 1)
            return out
        if isinstance(node, (list, tuple)):
            return [scrub(v, depth + 1) for v in node]
        if _is_url(node):
            return redact_url(node)
        return node

    return scrub(snapshot, 0)


def _is_url(value: Any) -> bool:
    return isinstance(value, str) and "://" in value


def redact_url(url: str) -> str:
    """``scheme://user:PASSWORD@host/...`` -> ``scheme://user:<redacted>@host/...`` (other strings unchanged)."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url)
        password = parts.password
    except ValueError:
        return url
    if password is None:
        return url
    userinfo, _, hostpart = parts.netloc.rpartition("@")
    user = userinfo.split(":", 1)[0]
    return parts._replace(netloc=f"{user}:{REDACTED}@{hostpart}").geturl()


def config_snapshot(cfg: BaseModel) -> dict[str, Any]:
    """``cfg`` as JSON-ready data with every secret redacted: what a study session stores as its config."""
    return redact_secrets(cfg.model_dump(mode="json"), type(cfg))
