"""The services' configuration: one frozen dataclass, sane defaults, bad values rejected by name."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from roadtrace.core.components import COMPONENTS as AUTOLABEL_COMPONENTS, parse_components
from roadtrace.core.errors import ConfigError  # noqa: F401  (the one ConfigError; .field names the setting)
from roadtrace.core.settings import read_mapping_file

# Labeler params that name backbones, files and devices on the server: never set per call.
SERVER_KEYS = ("features", "features_checkpoint", "features_device", "features_batch_size",
               "features_layers", "features_stride", "features_normalization", "features_shade_sigma",
               "features_min_height")
TOKEN_ENV = "ROADTRACE_TOKEN"
MiB = 1024 * 1024
MAX_ID_CHARS = 256  # request ids (echoed back) longer than this are refused

# Server-side maxima of the labeler params a call may set (roadtrace.v1.Autolabel params):
# beyond them a call is refused with INVALID_ARGUMENT naming the field and the maximum.  They
# bound the work one frame can ask for (CRF iterations, grid sizes, distances that grow the
# point sets); the paper's defaults sit well inside.
PARAM_MAXIMA: dict[str, float] = {
    "trajectory_length": 1000.0,  # m
    "lidar_fov": 360.0,  # degrees
    "height_filter_threshold": 100.0,  # m
    "distance_filter_threshold": 100.0,  # m
    "max_pcd2gnss_distance": 100.0,  # m
    "track_width": 10.0,  # m
    "max_center2wheel_distance": 100.0,  # m
    "occlusion_filter_pixel_threshold": 10000.0,  # px
    "occlusion_range_margin": 1000.0,  # m
    "height_label_std": 100.0,  # m
    "max_radial_dist": 500.0,  # m
    "gradient_label_std": 100.0,  # m
    "min_refrence_feats": 1_000_000,  # patches
    "camera_label_std": 100.0,
    "camera_positive_threshold": 1.0,
    "camera_negative_threshold": 1.0,
    "camera_negative_top_rows": 1.0,
    "camera_ridge": 1e6,
    "crf_iterations": 100,  # the paper uses 10; pydensecrf cannot be interrupted mid-run
    "crf_gaussian_sxy": 1000.0,  # px
    "crf_gaussian_compat": 1000.0,
    "crf_bilateral_sxy": 1000.0,  # px
    "crf_bilateral_srgb": 1000.0,
    "crf_bilateral_compat": 1000.0,
    "crf_scale": 1.0,
    "crop_start": 100_000,  # rows
    "crop_end": 100_000,  # rows
    "accumulate_frames": 20,  # a stream holds this many frames back before it answers
}
PARAM_VECTOR_MAX_ABS = 100.0  # m, each coordinate of center_scan_loc / l_wheel_scan_loc / r_wheel_scan_loc


@dataclass(frozen=True)
class ServiceConfig:
    # --- network -------------------------------------------------------------------------
    host: str = "127.0.0.1"  # bind address; 0.0.0.0 / :: only when asked for
    port: int = 50051  # 0 = an ephemeral port (the server reports which)
    unix_socket: str | None = None  # also listen on this Unix domain socket (clients on this host: unix:PATH)
    workers: int = 8  # gRPC worker threads (a stream holds one for its duration)
    max_streams: int | None = None  # open streams at once (None: workers // 2); always < workers,
    #   so unary calls and health keep a thread whatever the streams do
    stream_idle_s: float = 30.0  # a stream with no request received and no answer taken this long is ended
    max_concurrent_rpcs: int | None = 64  # beyond this, calls get RESOURCE_EXHAUSTED
    max_message_bytes: int = 64 * MiB  # send and receive limit per message
    grace_s: float = 10.0  # on SIGTERM / stop(): how long in-flight calls may finish
    # --- security ------------------------------------------------------------------------
    tls_cert: str | None = None  # PEM certificate chain; with tls_key enables TLS
    tls_key: str | None = None  # PEM private key
    token: str | None = dataclasses.field(default=None, repr=False)  # bearer token
    reflection: bool = True  # gRPC server reflection (grpc.reflection.v1 and v1alpha)
    metrics_port: int | None = None  # Prometheus /metrics on this port of `host` (None: off; 0: any free port)
    log_json: bool = False  # log records as one JSON object per line
    # --- input limits --------------------------------------------------------------------
    max_image_pixels: int = 4096 * 4096  # per image (decoded size)
    max_scan_points: int = 4_000_000  # per lidar scan
    max_batch_frames: int = 64  # frames per AutolabelBatch call (stream for more)
    max_batch_images: int = 32  # images per KServe ModelInfer call
    # --- segment service -----------------------------------------------------------------
    model: str | None = None  # ONNX file following the segmenter contract
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    threads: int = 0  # onnxruntime intra-op threads; 0 = onnxruntime's choice
    kserve: bool = True  # also serve inference.GRPCInferenceService (KServe v2)
    kserve_model_name: str = "road_segmentation"
    # --- autolabel service ---------------------------------------------------------------
    params: str | None = None  # labeler params file (YAML/JSON, the authors' names)
    features: str | None = None  # camera backbone (labeler registry name) overriding params
    components: tuple[str, ...] = AUTOLABEL_COMPONENTS
    crf: bool = True  # False: threshold the fused label instead of the CRF (as `autolabel --no-crf`)
    label_workers: int = 1  # worker processes labelling frames (each loads the backbone once)
    min_scan_rings: int = 8  # a scan with fewer populated rings is refused (no trajectory to find)

    @property
    def streams(self) -> int:
        """Streams allowed at once: leaves at least one worker thread to unary calls and health."""
        want = self.max_streams if self.max_streams is not None else max(1, self.workers // 2)
        return min(want, self.workers - 1)
    ray_address: str | None = None  # label large batches on Ray: local | auto | ray://HOST:10001
    ray_min_frames: int = 16  # AutolabelBatch calls with at least this many frames go to Ray
    ray_workers: int = 2  # label actors the server keeps on Ray

    def __post_init__(self):
        for name in ("providers", "components"):
            v = getattr(self, name)
            if isinstance(v, list):
                object.__setattr__(self, name, tuple(v))
        _validate(self)

    def replace(self, **changes: Any) -> "ServiceConfig":
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown service setting")
        return dataclasses.replace(self, **changes)

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None


def _int(cfg, name: str, lo: int, hi: int | None = None, optional: bool = False) -> None:
    v = getattr(cfg, name)
    if v is None and optional:
        return
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{name}: expected an integer, got {v!r}")
    if v < lo or (hi is not None and v > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(f"{name}: must be {bound}, got {v}")


def _opt_str(cfg, name: str) -> None:
    v = getattr(cfg, name)
    if v is not None and (not isinstance(v, str) or not v):
        raise ConfigError(f"{name}: expected a non-empty string or None, got {v!r}")


def _validate(cfg: ServiceConfig) -> None:
    if not isinstance(cfg.host, str) or not cfg.host.strip():
        raise ConfigError(f"host: expected an address, got {cfg.host!r}")
    _int(cfg, "port", 0, 65535)
    _int(cfg, "workers", 1, 1024)
    _int(cfg, "max_concurrent_rpcs", 1, optional=True)
    _int(cfg, "max_message_bytes", 1024, 2**31 - 1)
    _int(cfg, "max_image_pixels", 1)
    _int(cfg, "max_scan_points", 1)
    _int(cfg, "max_batch_frames", 1)
    _int(cfg, "max_batch_images", 1)
    _int(cfg, "threads", 0, 1024)
    _int(cfg, "max_streams", 1, optional=True)
    _int(cfg, "metrics_port", 0, 65535, optional=True)
    _int(cfg, "label_workers", 1, 64)
    _int(cfg, "min_scan_rings", 1, 1024)
    if cfg.max_streams is not None and cfg.max_streams >= cfg.workers:
        raise ConfigError(f"max_streams: must be < workers = {cfg.workers} (a thread stays free for "
                          f"unary calls and health), got {cfg.max_streams}")
    if isinstance(cfg.stream_idle_s, bool) or not isinstance(cfg.stream_idle_s, (int, float)) or not (
        math.isfinite(cfg.stream_idle_s) and cfg.stream_idle_s > 0
    ):
        raise ConfigError(f"stream_idle_s: must be a finite number > 0, got {cfg.stream_idle_s!r}")
    _int(cfg, "ray_min_frames", 1)
    _int(cfg, "ray_workers", 1, 4096)
    if isinstance(cfg.grace_s, bool) or not isinstance(cfg.grace_s, (int, float)) or not (
        math.isfinite(cfg.grace_s) and cfg.grace_s >= 0
    ):
        raise ConfigError(f"grace_s: must be a finite number >= 0, got {cfg.grace_s!r}")
    for name in ("reflection", "kserve", "crf", "log_json"):
        if not isinstance(getattr(cfg, name), bool):
            raise ConfigError(f"{name}: expected true/false, got {getattr(cfg, name)!r}")
    for name in ("tls_cert", "tls_key", "model", "params", "features", "ray_address", "unix_socket"):
        _opt_str(cfg, name)
    if (cfg.tls_cert is None) != (cfg.tls_key is None):
        missing = "tls_key" if cfg.tls_key is None else "tls_cert"
        raise ConfigError(f"{missing}: TLS needs both tls_cert and tls_key")
    if cfg.token is not None:
        t = cfg.token
        if not isinstance(t, str) or not t or any(c.isspace() or not (33 <= ord(c) < 127) for c in t):
            raise ConfigError("token: must be non-empty printable ASCII without spaces")
    if not isinstance(cfg.kserve_model_name, str) or not cfg.kserve_model_name:
        raise ConfigError(f"kserve_model_name: expected a non-empty string, got {cfg.kserve_model_name!r}")
    if not cfg.providers or not all(isinstance(p, str) and p for p in cfg.providers):
        raise ConfigError(f"providers: expected one or more provider names, got {cfg.providers!r}")
    object.__setattr__(cfg, "components", parse_components(cfg.components))


def read_token(path: str | None) -> str | None:
    """The bearer token from a file (first line), else from $ROADTRACE_TOKEN, else None.

    Tokens are never taken from the command line, where other users could read them.
    """
    import os

    if path is not None:
        try:
            text = open(path, encoding="utf-8").read()
        except OSError as e:
            raise ConfigError(f"token_file: cannot read {path} ({e.strerror})") from None
        token = text.strip().splitlines()[0].strip() if text.strip() else ""
        if not token:
            raise ConfigError(f"token_file: {path} is empty")
        return token
    return os.environ.get(TOKEN_ENV) or None


def read_config_file(path: str) -> dict[str, Any]:
    """A server config file (YAML, or JSON by its .json suffix): a flat mapping of ServiceConfig
    settings by field name (``workers: 8``, ``max_image_pixels: 4000000``, ...), plus
    ``token_file``.  Unknown keys are refused by name; values are checked as flags are."""
    data = read_mapping_file(path, "config")
    known = {f.name for f in dataclasses.fields(ServiceConfig)} - {"token"} | {"token_file"}
    for key in data:
        if key not in known:
            hint = " (put the token in a file and set token_file)" if key == "token" else ""
            raise ConfigError(f"config.{key}: unknown setting in {path}{hint}")
    return dict(data)
