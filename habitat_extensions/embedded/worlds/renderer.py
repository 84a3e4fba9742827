"""Headless OpenGL (moderngl on EGL) renderer: RGB, z-depth and instance ids in one pass.

One GL context per process, created lazily in the process that renders (VectorEnv workers are separate
processes; a context inherited through fork is never reused). It lives in the process's GL thread
(:mod:`.gl_thread`), where every GL call of the renderer runs: habitat-sim, in the same process, keeps its own
context current in its thread and may close (terminating the shared EGL display) without harm to ours.
Frames are rendered upside down (negated projection y, clockwise front faces) so the readback rows come out
top-first without a flip.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from habitat_extensions.dlopen_flags import preload_llvm_users
from habitat_extensions.embedded.worlds.gl_thread import GLThread, gl_thread
from habitat_extensions.semantics import MPCAT40_ID

_EGL_HELP = (
    "EGL rendering is unavailable ({err}). The embedded world renders headless with Mesa through EGL: "
    "install the Debian/Ubuntu packages libegl1 libegl-mesa0 libgl1-mesa-dri (apt-get install libegl1 "
    "libegl-mesa0 libgl1-mesa-dri)."
)

_VERT = """
#version 330
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in int in_id;
in int in_cat;
out vec3 v_world;
out vec3 v_normal;
out vec3 v_color;
out float v_depth;
flat out int v_id;
flat out int v_cat;
void main() {
    vec4 view = u_view * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_normal = in_normal;
    v_color = in_color;
    v_depth = -view.z;
    v_id = in_id;
    v_cat = in_cat;
    gl_Position = u_proj * view;
}
"""

_FRAG = """
#version 330
uniform int u_floor_cat;
uniform int u_wall_cat;
in vec3 v_world;
in vec3 v_normal;
in vec3 v_color;
in float v_depth;
flat in int v_id;
flat in int v_cat;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
layout(location = 2) out int f_id;

float hash3(vec3 p) {
    return fract(sin(dot(p, vec3(12.9898, 78.233, 37.719))) * 43758.5453);
}

void main() {
    vec3 n = normalize(v_normal);
    // Two directional lights + ambient (Lambert): faces of one box differ, so edges are visible.
    float lam = 0.35 + 0.5 * max(dot(n, normalize(vec3(0.4, 0.9, 0.3))), 0.0)
                     + 0.2 * max(dot(n, normalize(vec3(-0.6, 0.2, -0.7))), 0.0);
    // Cheap procedural texture by category: planks on floors, faint blocks on walls, grain elsewhere.
    float tex;
    if (v_cat == u_floor_cat) {
        float plank = floor(v_world.x * 6.0);
        tex = 0.85 + 0.15 * hash3(vec3(plank, floor(v_world.z * 1.5 + hash3(vec3(plank)) * 3.0), 1.0));
        tex *= 1.0 - 0.25 * step(0.95, fract(v_world.x * 6.0));
    } else if (v_cat == u_wall_cat) {
        tex = 0.93 + 0.07 * hash3(floor(v_world * 4.0));
    } else {
        tex = 0.8 + 0.2 * hash3(floor(v_world * 20.0) + float(v_id));
    }
    f_color = vec4(clamp(v_color * lam * tex, 0.0, 1.0), 1.0);
    f_depth = v_depth;
    f_id = v_id;
}
"""


def _create_context() -> Any:
    preload_llvm_users()  # triton after Mesa's RTLD_GLOBAL libLLVM crashes the process
    try:
        import moderngl

        return moderngl.create_standalone_context(backend="egl")
    except Exception as e:  # moderngl raises plain Exceptions for missing libEGL / drivers
        raise RuntimeError(_EGL_HELP.format(err=f"{type(e).__name__}: {e}")) from e


def gl() -> GLThread:
    """The process's GL thread and its moderngl EGL context (``.ctx``); call GL only through ``.call``."""
    return gl_thread(_create_context)


def get_context() -> Any:
    """The process's moderngl EGL context (created on first use, recreated after a fork). It is current only in
    the GL thread: use it through ``gl().call``."""
    return gl().ctx


def perspective(
    hfov_deg: float, width: int, height: int, near: float = 0.01, far: float = 100.0
) -> np.ndarray:
    """OpenGL projection matrix for a horizontal field of view (habitat's ``hfov``)."""
    tx = math.tan(math.radians(hfov_deg) / 2.0)
    ty = tx * height / width
    m = np.zeros((4, 4), dtype=np.float64)
    m[0, 0] = 1.0 / tx
    m[1, 1] = 1.0 / ty
    m[2, 2] = -(far + near) / (far - near)
    m[2, 3] = -2.0 * far * near / (far - near)
    m[3, 2] = -1.0
    return m


def camera_view(position: np.ndarray, rotation_matrix: np.ndarray) -> np.ndarray:
    """World -> camera matrix for a camera at ``position`` with world rotation ``rotation_matrix`` (3x3)."""
    v = np.eye(4)
    v[:3, :3] = rotation_matrix.T
    v[:3, 3] = -rotation_matrix.T @ np.asarray(position, dtype=np.float64)
    return v


class Renderer:
    """Renders one house (its GL buffers) at any resolution / HFOV; call :meth:`set_mesh` on scene switch."""

    def __init__(self) -> None:
        self._gl = gl()
        self.ctx = self._gl.ctx
        self._vao: Optional[Any] = None
        self._buffers: list[Any] = []
        self._fbos: dict[tuple[int, int], Any] = {}
        self.num_triangles = 0
        self.prog = self._gl.call(self._program)

    def _program(self) -> Any:
        prog = self.ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
        prog["u_floor_cat"].value = MPCAT40_ID["floor"]
        prog["u_wall_cat"].value = MPCAT40_ID["wall"]
        return prog

    def set_mesh(self, mesh: dict[str, np.ndarray]) -> None:
        """Upload a :func:`house.house_mesh` dict, releasing the previous scene's buffers."""
        self._gl.call(self._upload, mesh)

    def _upload(self, mesh: dict[str, np.ndarray]) -> None:
        self._release_mesh()
        f = np.concatenate([mesh["positions"], mesh["normals"], mesh["colors"]], axis=1).astype(np.float32)
        ids = np.stack([mesh["instance_ids"], mesh["category_ids"]], axis=1).astype(np.int32)
        vbo = self.ctx.buffer(np.ascontiguousarray(f).tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(ids).tobytes())
        self._buffers = [vbo, ibo]
        self._vao = self.ctx.vertex_array(
            self.prog,
            [(vbo, "3f 3f 3f", "in_pos", "in_normal", "in_color"), (ibo, "1i 1i", "in_id", "in_cat")],
        )
        self.num_triangles = len(f) // 3

    def release_mesh(self) -> None:
        self._gl.call(self._release_mesh)

    def _release_mesh(self) -> None:
        if self._vao is not None:
            self._vao.release()
        for b in self._buffers:
            b.release()
        self._vao, self._buffers, self.num_triangles = None, [], 0

    def _fbo(self, width: int, height: int) -> Any:
        fbo = self._fbos.get((width, height))
        if fbo is None:
            ctx = self.ctx
            fbo = ctx.framebuffer(
                color_attachments=[
                    ctx.renderbuffer((width, height), components=4),
                    ctx.renderbuffer((width, height), components=1, dtype="f4"),
                    ctx.renderbuffer((width, height), components=1, dtype="i4"),
                ],
                depth_attachment=ctx.depth_renderbuffer((width, height)),
            )
            self._fbos[(width, height)] = fbo
        return fbo

    def render(
        self,
        position: np.ndarray,
        rotation_matrix: np.ndarray,
        width: int,
        height: int,
        hfov_deg: float,
        want: tuple[bool, bool, bool] = (True, True, True),
    ) -> tuple[Optional[np.ndarray], Optional[np.ndarray], Optional[np.ndarray]]:
        """(rgb uint8 (H, W, 3), z-depth float32 (H, W) in metres (0 where nothing), ids int32 (H, W))."""
        if self._vao is None:
            raise RuntimeError("Renderer.render called before set_mesh")
        return self._gl.call(self._render, position, rotation_matrix, width, height, hfov_deg, want)

    def _render(
        self,
        position: np.ndarray,
        rotation_matrix: np.ndarray,
        width: int,
        height: int,
        hfov_deg: float,
        want: tuple[bool, bool, bool],
    ) -> tuple[Optional[np.ndarray], Optional[np.ndarray], Optional[np.ndarray]]:
        import moderngl

        ctx = self.ctx
        fbo = self._fbo(width, height)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        proj = perspective(hfov_deg, width, height)
        proj[1, :] *= -1.0  # upside down: readback rows then run top to bottom
        self.prog["u_proj"].write(proj.T.astype(np.float32).tobytes())
        self.prog["u_view"].write(camera_view(position, rotation_matrix).T.astype(np.float32).tobytes())
        ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        ctx.front_face = "cw"
        self._vao.render(moderngl.TRIANGLES)
        rgb = depth = ids = None
        if want[0]:
            rgb = np.empty((height, width, 3), dtype=np.uint8)
            fbo.read_into(rgb, components=3, attachment=0)
        if want[1]:
            depth = np.empty((height, width), dtype=np.float32)
            fbo.read_into(depth, components=1, attachment=1, dtype="f4")
        if want[2]:
            ids = np.empty((height, width), dtype=np.int32)
            fbo.read_into(ids, components=1, attachment=2, dtype="i4")
        return rgb, depth, ids

    def close(self) -> None:
        self._gl.call(self._close)

    def _close(self) -> None:
        self._release_mesh()
        for fbo in self._fbos.values():
            for a in (*fbo.color_attachments, fbo.depth_attachment):
                a.release()
            fbo.release()
        self._fbos.clear()
        self.prog.release()
