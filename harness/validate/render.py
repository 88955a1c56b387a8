"""Pictures of a multibody run: PNG frames and an animated GIF, rendered offscreen.

The scene is the robot's own MJCF with scenery (``model_xml(visual=True)``: checker floor of
10 cm squares, a sun casting shadows, the head part blue, the passive joint a red ball with
its axis); the camera follows the passive joint (low-passed, so the picture does not shake with
it) from the side; each picture carries t, theta, s_h and, once
|theta| > 1 rad, "head lost".

MuJoCo picks its OpenGL backend when it is imported (MUJOCO_GL), so the rendering runs in a
subprocess per backend tried: EGL (Debian's libegl1, libegl-mesa0 and Mesa's software renderer in
libgl1-mesa-dri), then
OSMesa (libosmesa6).  Without either, the run goes on and says why in one line.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

# Debian packages that provide each backend (for the message when none works)
GL_BACKENDS = (("egl", "libegl1 libegl-mesa0 libgl1-mesa-dri"), ("osmesa", "libosmesa6"))
FRAME_HEIGHT, FRAME_WIDTH = 360, 480
# Animation: one picture every ANIMATION_STEP s of the run, played in real time (10 fps).  A 10 s
# run is 100 pictures, ~2 MB.  Rendering is software OpenGL here (Mesa): ~0.2 s CPU per
# picture with the 1024-pixel shadow map of model_xml(visual=True) (0.24 s with 4096).
ANIMATION_STEP = 0.1
ANIMATION_SIZE = (360, 270)   # width, height
# From the side (world -Y towards +Y at azimuth 90): the head, the passive joint and the tail's
# hump behind it in one picture; aimed a little behind the passive joint, at the hump's middle
# height, so the head stays in the picture as it falls.
CAMERA_DISTANCE, CAMERA_ELEVATION, CAMERA_AZIMUTH = 1.7, -20.0, 95.0
CAMERA_AIM = np.array([-0.25, 0.0, 0.0])
CAMERA_AIM_HEIGHT = 0.08
# Time constant of the camera's follow (s): it keeps up with the gait (~5 cm/s) but not with a
# falling head.
CAMERA_TAU = 0.5
HEAD_LOST_THETA = 1.0


def render_run(xml_visual: str, times, qpos, theta, s_h, folder: Path, still_times=(),
               animation: str | None = "animation.gif") -> dict:
    """Render the states (qpos rows at ``times``) of one run into ``folder``: a PNG per time in
    still_times (those among ``times``) and, if ``animation``, every state into that GIF.
    Returns {"message": one line, "animation": path or None, "frames": [paths]}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    blob = folder / "states.npz"
    np.savez(blob, times=np.asarray(times, float), qpos=np.asarray(qpos, float), theta=np.asarray(theta, float),
             s_h=np.asarray(s_h, float), still_times=np.asarray(still_times, float), xml=np.array(xml_visual),
             animation=np.array(animation or ""))
    errors = []
    try:
        for backend, package in GL_BACKENDS:
            env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
            proc = subprocess.run([sys.executable, "-m", "harness.validate.render", str(blob)], env=env,
                                  capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2])
            if proc.returncode == 0:
                frames = sorted(str(p) for p in folder.glob("frame_t*.png"))
                gif = folder / animation if animation else None
                return {"message": f"{len(frames)} frames" + (f" and {gif.name} ({gif.stat().st_size / 1e6:.1f} MB)"
                                                            if gif else "")
                        + f" rendered with MUJOCO_GL={backend} into {folder}",
                        "animation": str(gif) if gif else None, "frames": frames, "backend": backend}
            errors.append(f"{backend} (Debian {package}): {(proc.stderr.strip().splitlines() or ['failed'])[-1]}")
    finally:
        blob.unlink(missing_ok=True)
    return {"message": "rendering skipped, no OpenGL context (" + "; ".join(errors) + ")", "animation": None,
            "frames": [], "backend": None}


def _overlay(image, t, theta, s_h):
    from PIL import Image, ImageDraw, ImageFont
    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img, "RGBA")
    try:
        font = ImageFont.load_default(size=18)
    except TypeError:   # Pillow < 10.1
        font = ImageFont.load_default()
    lost = abs(theta) > HEAD_LOST_THETA
    text = f"t = {t:5.2f} s   theta = {theta:+.3f} rad   s_h = {s_h:.3f} m" + ("   HEAD LOST" if lost else "")
    draw.rectangle((0, 0, img.width, 28), fill=(0, 0, 0, 150))
    draw.text((8, 4), text, fill=(255, 90, 90) if lost else (255, 255, 255), font=font)
    return img


def _render_main(blob_path: str) -> None:
    import mujoco
    blob = np.load(blob_path)
    folder = Path(blob_path).parent
    model = mujoco.MjModel.from_xml_string(str(blob["xml"]))
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, FRAME_HEIGHT, FRAME_WIDTH)
    camera = mujoco.MjvCamera()
    camera.distance, camera.elevation, camera.azimuth = CAMERA_DISTANCE, CAMERA_ELEVATION, CAMERA_AZIMUTH
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "passive_joint")
    times, stills = blob["times"], blob["still_times"]
    animation = str(blob["animation"])
    pictures, look = [], None
    for i, (t, qpos) in enumerate(zip(times, blob["qpos"])):
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        target = data.site_xpos[site] + CAMERA_AIM
        target[2] = CAMERA_AIM_HEIGHT
        if look is None:
            look = target
        else:
            a = 1.0 - math.exp(-(t - times[i - 1]) / CAMERA_TAU)
            look = look + a * (target - look)
        camera.lookat[:] = look
        renderer.update_scene(data, camera)
        img = _overlay(renderer.render(), float(t), float(blob["theta"][i]), float(blob["s_h"][i]))
        if np.any(np.abs(stills - t) < 1e-9):
            img.save(folder / f"frame_t{t:05.2f}.png")
        if animation:   # smaller and 64 colours: ~20 kB a picture (the floor's detail costs most)
            pictures.append(img.resize(ANIMATION_SIZE).quantize(colors=64, dither=0))
    if animation and pictures:
        import imageio.v3 as iio
        step = float(np.median(np.diff(times))) if len(times) > 1 else ANIMATION_STEP
        iio.imwrite(folder / animation, [np.asarray(p.convert("RGB")) for p in pictures], duration=1000 * step,
                    loop=0)


if __name__ == "__main__":
    _render_main(sys.argv[1])
