"""Pictures of the multibody robot (harness/validate/render.py): frames and the animation."""
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from system_deps import missing  # noqa: E402


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, Params, model_xml
    from harness.validate.render import render_run
    snake = MultibodySnake(Params(settle_time=0.2), 5)
    snake.reset(0.45, psi0=snake.psi0_ref(0.45))
    times, qpos, theta, s_h = [], [], [], []
    for i in range(4):
        times.append(0.05 * i)
        qpos.append(snake.data.qpos.copy())
        theta.append(snake.theta)
        s_h.append(0.45)
        for _ in range(50):
            snake.step(0.0, 0.45, 1e-3)
    folder = tmp_path_factory.mktemp("render")
    result = render_run(model_xml(snake.gait, visual=True), times, qpos, theta, s_h, folder, still_times=(0.05,))
    if result["backend"] is None:
        missing(f"offscreen rendering ({result['message']})", "libegl1 libegl-mesa0 libgl1-mesa-dri (or libosmesa6)")
    return result


def test_frames_and_animation_are_written(rendered):
    import imageio.v3 as iio
    assert [p.rsplit("/", 1)[-1] for p in rendered["frames"]] == ["frame_t00.05.png"]
    gif = iio.imread(rendered["animation"], index=None)
    assert gif.shape[0] == 4 and gif.shape[1:3] == (270, 360)
    assert Path(rendered["animation"]).stat().st_size < 4 * 60e3   # ~20 kB a picture


def test_frame_shows_the_floor_the_head_and_the_passive_joint(rendered):
    from PIL import Image
    img = np.asarray(Image.open(rendered["frames"][0]).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    floor = img[-60:]                               # the checker: light and dark squares
    assert floor.mean(axis=2).std() > 10
    assert np.count_nonzero((b > r + 60) & (b > g + 20)) > 200      # the blue head part
    assert np.count_nonzero((r > 150) & (g < 80) & (b < 80)) > 50   # the red passive joint
    assert np.all(img[5:25, 5:300].mean(axis=(0, 1)) < 200)         # the overlay's dark band with text
