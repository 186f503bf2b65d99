"""Fast RGB frames from a MuJoCo camera, for videos and pictures (not for the policy's input)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .pointcloud import fit_offscreen_buffer, disable_costly_lighting, ensure_gl_backend

if TYPE_CHECKING:
    import mujoco


class FrameRenderer:
    """Owns one `mujoco.Renderer` at a fixed size; shadows and reflections are off for speed.

    `flip` rotates the image by 180 degrees, for cameras that are mounted upside down (MetaWorld's
    corner2 looks at the table with its image-up axis pointing down).
    """

    def __init__(self, model: "mujoco.MjModel", camera: str | int, height: int, width: int, flip: bool = False):
        ensure_gl_backend()
        import mujoco

        if isinstance(camera, str):
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if cam_id < 0:
                raise ValueError(f"camera {camera!r} is not in the model")
        else:
            cam_id = int(camera)
        self.cam_id = cam_id
        self.flip = flip
        fit_offscreen_buffer(model, height, width)
        self._renderer = mujoco.Renderer(model, height, width)
        disable_costly_lighting(self._renderer)

    def render(self, data: "mujoco.MjData") -> np.ndarray:
        """(H, W, 3) uint8 frame of the current state."""
        if self._renderer is None:
            raise RuntimeError("render() called after close()")
        self._renderer.update_scene(data, camera=self.cam_id)
        img = self._renderer.render()
        return np.ascontiguousarray(img[::-1, ::-1]) if self.flip else img

    def close(self) -> None:
        """Free the GL context now rather than at interpreter exit."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RenderedEnv:
    """What the suites' envs share for pictures: ``render()`` from one camera with a renderer made on first
    use, and ``close()`` of whatever GL and simulator resources they hold. A suite sets ``_frame_source()``
    (model, data, camera, flip) and lists its closable attributes in ``_resources``."""

    render_mode: str | None
    render_size: tuple[int, int]
    _frames: FrameRenderer | None = None
    _resources: tuple[str, ...] = ("_camera", "_frames")

    def _frame_source(self) -> tuple["mujoco.MjModel", "mujoco.MjData", str | int, bool]:
        raise NotImplementedError

    def render(self) -> np.ndarray | None:
        """RGB frame (H, W, 3) uint8 from the suite's video camera, or None without a render mode."""
        if self.render_mode is None:
            return None
        model, data, camera, flip = self._frame_source()
        if self._frames is None:
            h, w = self.render_size
            self._frames = FrameRenderer(model, camera, h, w, flip=flip)
        return self._frames.render(data)

    def close(self) -> None:
        """Free the renderers (EGL contexts) and the simulator now rather than at interpreter exit."""
        for name in self._resources:
            resource = getattr(self, name, None)
            if resource is not None:
                resource.close()
                setattr(self, name, None)
        super().close()  # gymnasium.Env's
