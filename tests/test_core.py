"""roadtrace.core: the shared definitions (errors, components, metrics, contract, device)."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from roadtrace.core.components import COMPONENTS, LIDAR_COMPONENTS, format_components, parse_components
from roadtrace.core.errors import ConfigError, FrameError, InputError, RoadtraceError


# --------------------------------------------------------------------------- errors
def test_errors_carry_the_field():
    e = FrameError("calibration.camera_matrix", "focal lengths must be positive")
    assert str(e) == "calibration.camera_matrix: focal lengths must be positive"
    assert e.field == "calibration.camera_matrix" and e.reason() == "focal lengths must be positive"
    one = ConfigError("crf_scale: must be in (0, 1], got 2")  # the one-argument spelling
    assert one.field == "crf_scale" and one.reason() == "must be in (0, 1], got 2"
    assert ConfigError("no field here").field is None
    assert InputError("image.raw", "empty").status == "INVALID_ARGUMENT"
    assert all(issubclass(c, RoadtraceError) and issubclass(c, ValueError)
               for c in (FrameError, ConfigError, InputError))
    back = pickle.loads(pickle.dumps(e))  # worker processes send errors back pickled
    assert type(back) is FrameError and back.field == e.field and str(back) == str(e)


def test_one_config_error_class_everywhere():
    from roadtrace.labeler.config import ConfigError as labeler_error
    from roadtrace.labeler.frame import FrameError as frame_error
    from roadtrace.service.config import ConfigError as service_error

    assert labeler_error is ConfigError and service_error is ConfigError and frame_error is FrameError


def test_labeler_errors_map_to_wire_fields_by_field():
    from roadtrace.service.autolabel import _retag

    e = _retag(FrameError("calibration.extrinsics", "not rigid"), "frames[2].")
    assert e.field == "frames[2].calibration.extrinsics" and str(e).endswith(": not rigid")
    # a message whose text has ": " inside the reason keeps it whole
    e = _retag(ConfigError("crf_mode", "must be one of ('full', 'fast'): got 'x'"), "params.")
    assert e.field == "params.crf_mode" and e.reason() == "must be one of ('full', 'fast'): got 'x'"
    assert _retag(FrameError("no field"), "params.").field == "params"


# --------------------------------------------------------------------------- components
@pytest.mark.parametrize("spec, want", [
    ("camera,height,gradient", COMPONENTS),
    ("gradient, camera", ("camera", "gradient")),
    (["height"], ("height",)),
    (["camera,height", "gradient"], COMPONENTS),  # `serve autolabel --components` word list
    (("gradient", "height"), LIDAR_COMPONENTS),
])
def test_parse_components(spec, want):
    assert parse_components(spec) == want
    assert parse_components(format_components(want)) == want


@pytest.mark.parametrize("spec, match", [
    ("camera,sky", "unknown component 'sky'"),
    ("", "empty"),
    (" , ", "empty"),
    ("camera,camera", "'camera' named twice"),
    ("C+H+G", "unknown component 'C\\+H\\+G'"),
    ([1], "expected component names"),
])
def test_parse_components_rejects_by_name(spec, match):
    with pytest.raises(ConfigError, match=match) as ei:
        parse_components(spec)
    assert ei.value.field == "components"


def test_lidar_components_refuse_the_camera():
    with pytest.raises(ConfigError, match="unknown component 'camera'"):
        parse_components(["camera"], allowed=LIDAR_COMPONENTS)


# --------------------------------------------------------------------------- metrics
def test_training_validation_scores_like_evaluate():
    """predictor.train.evaluate scores with core.metrics: an empty prediction of a frame with
    road is precision 0 (it was 1.0 in training and 0.0 in `evaluate` before), and the IoU
    matches ``scores`` of the summed counts."""
    torch = pytest.importorskip("torch")
    from roadtrace.core.metrics import scores
    from roadtrace.predictor.train import evaluate

    class Constant(torch.nn.Module):
        def __init__(self, logit):
            super().__init__()
            self.logit = logit

        def forward(self, x):
            return torch.full((x.shape[0], x.shape[2], x.shape[3]), self.logit)

    label = torch.zeros(2, 4, 4)
    label[:, :, :2] = 1.0  # 16 road pixels
    batch = {"image": torch.zeros(2, 3, 4, 4), "label": label, "has_gt": torch.tensor([False, False]),
             "gt": torch.zeros(2, 4, 4)}
    nothing = evaluate(Constant(-20.0), [batch], torch.device("cpu"), threshold=0.5)
    assert nothing["val_precision"] == 0.0 and nothing["val_recall"] == 0.0 and nothing["val_iou"] == 0.0
    assert nothing["val_precision"] == scores(0, 0, 16)["precision"]
    everything = evaluate(Constant(20.0), [batch], torch.device("cpu"), threshold=0.5)
    assert everything["val_iou"] == pytest.approx(scores(16, 16, 0)["iou"]) == pytest.approx(0.5)
    assert everything["val_recall"] == 1.0 and everything["val_precision"] == pytest.approx(0.5)


# --------------------------------------------------------------------------- the mask reader
def test_one_mask_reader(tmp_path):
    from roadtrace.core import atomic

    m = np.zeros((3, 4), np.uint8)
    m[1, 1:3] = 255
    want = m > 0
    assert np.array_equal(atomic.decode_mask(atomic.encode_png(m, rgb=False)), want)
    assert np.array_equal(atomic.decode_mask(atomic.encode_png((m > 0).astype(np.uint8), rgb=False)), want)  # 0/1
    grey3 = np.repeat(m[:, :, None], 3, axis=2)  # a grey mask saved as RGB is fine
    assert np.array_equal(atomic.decode_mask(atomic.encode_png(grey3)), want)
    colour = grey3.copy()
    colour[0, 0] = (255, 0, 0)
    with pytest.raises(ValueError, match="gt: a colour image, not a mask"):
        atomic.decode_mask(atomic.encode_png(colour), what="gt")
    with pytest.raises(ValueError, match="not a readable image"):
        atomic.decode_mask(b"not a png")
    atomic.write_png(tmp_path / "m.png", m, rgb=False)
    assert np.array_equal(atomic.read_mask(tmp_path / "m.png"), want)
    with pytest.raises(FileNotFoundError, match="missing file"):
        atomic.read_mask(tmp_path / "none.png")


# --------------------------------------------------------------------------- the ONNX contract
def test_one_resize_rule_for_service_and_prediction(tmp_path):
    """A (100, 50) image for a (60, 80) model: more pixels than the model (the service used
    to shrink it with area) but narrower (offline prediction grew it bilinearly).  Now both
    resize by core.contract and give the same probability."""
    pytest.importorskip("onnxruntime")
    import cv2

    from roadtrace.core import contract
    from roadtrace.export.contract import reference_model
    from roadtrace.predictor.predict import OnnxPredictor, predict_probabilities
    from roadtrace.service.model import Segmenter

    img = np.random.default_rng(0).integers(0, 256, (100, 50, 3), dtype=np.uint8)
    small = contract.resize_image(img, 60, 80)
    assert np.array_equal(small, cv2.resize(img, (80, 60), interpolation=cv2.INTER_LINEAR))
    assert not np.array_equal(small, cv2.resize(img, (80, 60), interpolation=cv2.INTER_AREA))
    assert contract.resize_image(img, 100, 50) is img  # the model's size: untouched
    path = reference_model(tmp_path / "ref.onnx", 60, 80)
    served, masks, _ = Segmenter(path).segment([img])
    offline = predict_probabilities(OnnxPredictor(path), [img])
    assert served[0].shape == offline[0].shape == (100, 50)
    np.testing.assert_allclose(served[0], offline[0], atol=1e-6)


def test_one_strict_metadata_reader(tmp_path):
    pytest.importorskip("onnxruntime")
    from roadtrace.core import contract
    from roadtrace.export.contract import reference_model
    from roadtrace.predictor.predict import OnnxPredictor, PredictError
    from roadtrace.service.model import ModelError, Segmenter

    props = contract.metadata_props(60, 80, 0.4, "deeplab", ["s1"], "fp32", "1.0")
    meta = contract.read_metadata(props, (-1, 60, 80, 3))
    assert (meta.input_height, meta.input_width, meta.threshold, meta.trained_on) == (60, 80, 0.4, ("s1",))
    for key, value, match in ((contract.INPUT_HEIGHT, "61", "differs from the graph"),
                              (contract.THRESHOLD, "1.5", "must lie in"),
                              (contract.COLOR_ORDER, "YUV", "RGB or BGR"),
                              (contract.LAYOUT, "NCHW", "only NHWC")):
        with pytest.raises(contract.ContractError, match=match) as ei:
            contract.read_metadata(dict(props, **{key: value}), (-1, 60, 80, 3))
        assert ei.value.field == f"metadata {key}"
        bad = reference_model(tmp_path / f"{key}.onnx", 60, 80, props={key: value})
        with pytest.raises(ModelError, match=match):  # the service and offline prediction
            Segmenter(bad)  # reject the same files for the same reason
        with pytest.raises(PredictError, match=match):
            OnnxPredictor(bad)
    with pytest.raises(contract.ContractError, match="model output 'mask': missing"):
        contract.check_io({"image": ("tensor(uint8)", ["N", 60, 80, 3])}, {"probability": "tensor(float)"})


# --------------------------------------------------------------------------- device
@pytest.mark.parametrize("value, count, want", [
    ("auto", 0, "cpu"), ("auto", 2, "cuda"), (None, 0, "cpu"), ("cpu", 2, "cpu"),
    ("cuda", 1, "cuda"), ("cuda:1", 2, "cuda:1"),
])
def test_resolve_device(value, count, want):
    from roadtrace.core.device import resolve_device

    assert resolve_device(value, count) == want


@pytest.mark.parametrize("value, count, match", [
    ("mps", 0, "expected auto, cpu, cuda or cuda:N, got 'mps'"),  # one rule: no mps anywhere
    ("gpu0", 0, "expected auto"), ("cuda", 0, "CUDA is not available"),
    ("cuda:2", 2, "only 2 CUDA device"),
])
def test_resolve_device_refuses_by_field(value, count, match):
    from roadtrace.core.device import resolve_device

    with pytest.raises(ConfigError, match=match) as ei:
        resolve_device(value, count, field="features_device")
    assert ei.value.field == "features_device"


def test_every_stage_checks_the_device_the_same_way():
    from roadtrace.labeler.config import LabelerConfig
    from roadtrace.predictor.config import TrainConfig

    with pytest.raises(ConfigError, match="features_device: expected auto"):
        LabelerConfig(features_device="mps")
    with pytest.raises(ConfigError, match="device: expected auto"):
        TrainConfig(data=("x",), device="mps")


def test_config_choices_are_the_modules_tuples():
    from roadtrace.labeler import config, crf, fusion
    from roadtrace.labeler.camera import discriminant, label, prototype

    assert config._CHOICES["crf_mode"] is crf.CRF_MODES
    assert config._CHOICES["fusion_mode"] is fusion.FUSION_MODES
    assert config._CHOICES["camera_scoring"] is label.CAMERA_SCORINGS
    assert config._CHOICES["camera_negatives"] is discriminant.NEGATIVE_SOURCES
    assert set(prototype.SCORINGS) < set(label.CAMERA_SCORINGS)


# --------------------------------------------------------------------------- registries
def test_one_registry_style_for_backbones_and_archs():
    from roadtrace.core.registry import Registry
    from roadtrace.labeler.camera import registry as backbones
    from roadtrace.predictor import models

    assert isinstance(backbones.BACKBONES, Registry) and isinstance(models._ARCH_REGISTRY, Registry)
    assert models.list_archs() == sorted(models.ARCHS)
    assert "efficientnet-lite0" in backbones.list_backbones()
    with pytest.raises(backbones.BackboneError, match="features: unknown backbone 'nope' .*known: .*efficientnet-lite0"):
        backbones.create_backbone("nope")
    with pytest.raises(models.WeightsError, match="arch: unknown architecture 'nope' .*known: .*deeplabv3_resnet50"):
        models.build_segmenter("nope")
    reg = Registry("thing")

    @reg.register("a", colour="red")
    def make_a(x):
        return ("a", x)

    assert reg.create("a", 3) == ("a", 3) and reg.entry("a").info == {"colour": "red"}
    reg.register("a")(make_a)  # the same builder again: a no-op
    with pytest.raises(ConfigError, match="'a' is already registered"):
        reg.register("a")(lambda x: x)
