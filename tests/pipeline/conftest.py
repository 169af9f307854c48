from pathlib import Path

import pytest

from structsplat.models.presets import create_model, save_checkpoint

FIXTURES = Path(__file__).parents[1] / "fixtures"
EXAMPLES = Path(__file__).parents[2] / "examples"


@pytest.fixture(scope="session")
def small_checkpoint(tmp_path_factory):
    """Our checkpoint format holding the official small-fixture weights (56x98 model)."""
    model = create_model("structsplat-small", weights=FIXTURES / "structsplat_small" / "weights.safetensors").model
    return save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "small", preset="structsplat-small")


@pytest.fixture(scope="session")
def fox():
    return EXAMPLES / "fox" / "images"


@pytest.fixture(scope="session")
def apple_video():
    return EXAMPLES / "apple_video" / "apple.mp4"


@pytest.fixture
def model_calls(monkeypatch):
    """Replace model creation (both names the CLI reaches) by a spy that records and refuses."""
    import structsplat.models.presets as presets
    import structsplat.pipeline as pipeline

    calls = []

    def spy(*args, **kwargs):
        calls.append(args)
        raise AssertionError("the model was loaded")

    monkeypatch.setattr(presets, "create_model", spy)
    monkeypatch.setattr(pipeline, "create_model", spy)
    return calls


@pytest.fixture(scope="session")
def apple_clip(tmp_path_factory, apple_video) -> Path:
    """``apple.mp4`` cut to every 7th frame (frames 0, 7, …, 49: 8 frames, 0.8 s at 10 fps, H.264, full size): a
    real video whose structure from motion costs a fraction of the 50-frame clip's, for the tests where a video
    input goes through the product but the clip's length is not what they check."""
    import av

    out = tmp_path_factory.mktemp("apple_clip") / "apple.mp4"
    with av.open(str(apple_video)) as src, av.open(str(out), "w") as dst:
        stream_in = src.streams.video[0]
        stream = dst.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = stream_in.width, stream_in.height, "yuv420p"
        for i, frame in enumerate(src.decode(stream_in)):
            if i % 7 == 0:
                dst.mux(stream.encode(av.VideoFrame.from_ndarray(frame.to_ndarray(format="rgb24"), format="rgb24")))
        dst.mux(stream.encode())
    return out
