"""The simulator's camera drawn with OpenGL: the World's own boxes, cylinders and floor as
triangles, on a headless EGL context (moderngl; Mesa's llvmpipe on a machine without a GPU, the
GPU's driver where there is one).

It draws what pybullet's TinyRenderer draws from the same scene, in as few draw calls as
possible (the static scene in two, one a shader: flat and textured; the moving obstacles in
their own buffer, rewritten each frame): flat-coloured boxes and
cylinders lit by one directional light (ambient + diffuse, and a little specular as
TinyRenderer has it), the floor's texture mipmapped. It reads back RGB, the distance along the
optical axis and the body under each pixel (for the foil's depth); World applies the exposure,
the depth camera's noise, range and holes as it does for TinyRenderer's images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# pybullet's TinyRenderer defaults (getCameraImage) where the hall sets none.
AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.6, 0.35, 0.05, 8.0
CYLINDER_SIDES = 16

# Lit per vertex: every face of a box (and every strip of a cylinder) has one normal, so with a
# directional light the diffuse term is the same as per pixel, at a fraction of llvmpipe's cost;
# the floor's texture is sampled by a second program, in its own draw call, so that no other
# pixel pays for it.
_VERTEX = """
#version 330
uniform mat4 view_projection;
uniform vec3 light;  // towards the light
uniform vec3 eye;    // the camera's position
uniform float ambient;
uniform float diffuse;
uniform float specular;
uniform float shininess;
in vec3 position;
in vec3 normal;
in vec3 colour;
in vec2 uv;
in float body;
out vec3 v_colour;
out vec2 v_uv;
flat out int v_body;
void main() {
    gl_Position = view_projection * vec4(position, 1.0);
    float lit = max(dot(normal, light), 0.0);
    vec3 reflected = reflect(-light, normal);
    float shine = lit > 0.0 ? pow(max(dot(reflected, normalize(eye - position)), 0.0), shininess) : 0.0;
    v_colour = colour * (ambient + diffuse * lit) + specular * shine;
    v_uv = uv;
    v_body = int(body);
}
"""

_FRAGMENT = """
#version 330
{uniforms}
in vec3 v_colour;
in vec2 v_uv;
flat in int v_body;
layout(location = 0) out vec4 colour;
layout(location = 1) out int body;
void main() {{
    colour = vec4({albedo}, 1.0);
    body = v_body;
}}
"""
_FLAT = _FRAGMENT.format(uniforms="", albedo="v_colour")
_TEXTURED = _FRAGMENT.format(
    uniforms="uniform sampler2D floor_texture;", albedo="texture(floor_texture, v_uv).rgb * v_colour"
)


@dataclass
class SceneGeometry:
    """Triangles of a World, as it builds them: per vertex position, normal, colour, floor uv
    (−1 where untextured) and the pybullet body id (for the foil's pixels)."""

    vertices: list[np.ndarray] = field(default_factory=list)

    def box(self, half_extents, position, yaw: float, colour, body: int, uv_box=None) -> None:
        """A box; `uv_box` ((low x, low y), (high x, high y)) maps the floor texture on its top."""
        hx, hy, hz = (float(v) for v in half_extents)
        corners = np.array(
            [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        )
        faces = [  # (corner indices counter-clockwise seen from outside, normal)
            ((0, 2, 3, 1), (-1, 0, 0)), ((4, 5, 7, 6), (1, 0, 0)),
            ((0, 1, 5, 4), (0, -1, 0)), ((2, 6, 7, 3), (0, 1, 0)),
            ((0, 4, 6, 2), (0, 0, -1)), ((1, 3, 7, 5), (0, 0, 1)),
        ]  # fmt: skip
        rotation = _yaw(yaw)
        world = corners @ rotation.T + np.asarray(position, float)
        rows = []
        for indices, normal in faces:
            normal_world = rotation @ np.asarray(normal, float)
            textured = uv_box is not None and normal[2] == 1
            for corner in (indices[0], indices[1], indices[2], indices[0], indices[2], indices[3]):
                point = world[corner]
                uv = (-1.0, -1.0)
                if textured:
                    (lx, ly), (ux, uy) = uv_box
                    uv = ((point[0] - lx) / (ux - lx), (point[1] - ly) / (uy - ly))
                rows.append([*point, *normal_world, *colour[:3], *uv, body])
        self.vertices.append(np.asarray(rows, np.float32))

    def cylinder(self, radius: float, height: float, position, colour, body: int) -> None:
        """An upright cylinder standing on the floor at `position` (its centre)."""
        x, y, z = (float(v) for v in position)
        angles = np.linspace(0.0, 2 * math.pi, CYLINDER_SIDES + 1)
        bottom, top = z - height / 2, z + height / 2
        rows = []
        for a, b in zip(angles[:-1], angles[1:], strict=True):
            pa = (x + radius * math.cos(a), y + radius * math.sin(a))
            pb = (x + radius * math.cos(b), y + radius * math.sin(b))
            na, nb = (math.cos(a), math.sin(a), 0.0), (math.cos(b), math.sin(b), 0.0)
            side = [
                (pa, bottom, na),
                (pb, bottom, nb),
                (pb, top, nb),
                (pa, bottom, na),
                (pb, top, nb),
                (pa, top, na),
            ]
            rows += [[*p, h, *n, *colour[:3], -1.0, -1.0, body] for p, h, n in side]
            rows += [[x, y, top, 0, 0, 1, *colour[:3], -1, -1, body]]
            rows += [
                [*pa, top, 0, 0, 1, *colour[:3], -1, -1, body],
                [*pb, top, 0, 0, 1, *colour[:3], -1, -1, body],
            ]
        self.vertices.append(np.asarray(rows, np.float32))

    def array(self) -> np.ndarray:
        return np.concatenate(self.vertices) if self.vertices else np.zeros((0, 12), np.float32)


def _yaw(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class GLCamera:
    """`render(view, projection) -> (rgb uint8 [H, W, 3], distance float32 [H, W] in metres
    along the optical axis, body int32 [H, W], −1 where nothing is)`; `view` and `projection`
    are pybullet's column-major 4×4 matrices (computeViewMatrix, computeProjectionMatrixFOV).
    Raises RuntimeError when no EGL context can be had (World then uses TinyRenderer)."""

    def __init__(self, width: int, height: int, near_m: float, far_m: float, floor_texture=None):
        import moderngl

        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as error:  # moderngl raises plain Exceptions for a missing EGL
            raise RuntimeError(f"no EGL context ({error})") from None
        self.width, self.height, self.near_m, self.far_m = width, height, near_m, far_m
        ctx = self.ctx
        self.programs = [
            ctx.program(vertex_shader=_VERTEX, fragment_shader=_FLAT),
            ctx.program(vertex_shader=_VERTEX, fragment_shader=_TEXTURED),
        ]
        self.colour = ctx.renderbuffer((width, height), components=4)
        self.body = ctx.renderbuffer((width, height), components=1, dtype="i4")
        self.depth = ctx.depth_renderbuffer((width, height))
        self.frame = ctx.framebuffer(color_attachments=[self.colour, self.body], depth_attachment=self.depth)
        pixels = np.full((1, 1, 3), 255, np.uint8) if floor_texture is None else floor_texture
        self.texture = ctx.texture(
            (pixels.shape[1], pixels.shape[0]), 3, np.ascontiguousarray(pixels).tobytes()
        )
        self.texture.build_mipmaps()
        # Trilinear; anisotropic filtering would sharpen the floor far ahead, at 3-4× the cost.
        self.texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self._arrays: list = []  # (vertex array, buffer, vertex count) of the static scene
        self._moving: list = []  # the same of the moving obstacles

    def close(self) -> None:
        self.ctx.release()

    def set_scene(self, static: np.ndarray) -> None:
        """The static scene: one draw call for what is flat-coloured, one for the floor."""
        self._release(self._arrays)
        self._arrays = self._vertex_arrays(static)

    def set_moving(self, moving: np.ndarray) -> None:
        """The moving obstacles' triangles where they are now (a few boxes: rewritten each frame)."""
        self._release(self._moving)
        self._moving = self._vertex_arrays(moving)

    def _vertex_arrays(self, vertices: np.ndarray) -> list:
        textured = vertices[:, 9] > -0.5 if len(vertices) else np.zeros(0, bool)  # untextured: uv = -1
        arrays = []
        for index, rows in enumerate((vertices[~textured], vertices[textured])):
            if len(rows):
                buffer = self.ctx.buffer(np.ascontiguousarray(rows, np.float32).tobytes())
                program = self.programs[index]
                if "uv" in program:
                    layout = (buffer, "3f 3f 3f 2f 1f", "position", "normal", "colour", "uv", "body")
                else:  # the flat program reads no uv: skip its 8 bytes
                    layout = (buffer, "3f 3f 3f 2x4 1f", "position", "normal", "colour", "body")
                arrays.append((self.ctx.vertex_array(program, [layout]), buffer, len(rows)))
        return arrays

    @staticmethod
    def _release(arrays: list) -> None:
        for vertex_array, buffer, _ in arrays:
            vertex_array.release()
            buffer.release()

    def render(self, view, projection, eye, light, ambient=None, diffuse=None, bodies: bool = True):
        """`bodies` False: no body ids read back (None; World needs them only for foil)."""
        # pybullet's matrices are column-major: read row-major they are the transposes, whose
        # product V^T P^T = (P V)^T is, in bytes, P V in the column-major order GL reads. The
        # image is drawn upside down (clip y negated), so that GL's bottom-up rows read back
        # top-down, as the camera's, with no copy.
        view = np.asarray(view, np.float32).reshape(4, 4)
        projection = np.asarray(projection, np.float32).reshape(4, 4) * np.float32([1, -1, 1, 1])
        for program in self.programs:
            program["view_projection"].write((view @ projection).tobytes())
            program["eye"].value = tuple(float(v) for v in eye)
            program["light"].value = tuple(float(v) for v in light)
            program["ambient"].value = AMBIENT if ambient is None else float(ambient)
            program["diffuse"].value = DIFFUSE if diffuse is None else float(diffuse)
            program["specular"].value = SPECULAR
            program["shininess"].value = SHININESS
        self.texture.use(0)
        self.programs[1]["floor_texture"].value = 0
        ctx = self.ctx
        self.frame.use()
        ctx.enable(ctx.DEPTH_TEST)
        self.frame.clear(1.0, 1.0, 1.0, 1.0, depth=1.0)  # TinyRenderer's background is white
        for vertex_array, _, count in self._arrays + self._moving:
            vertex_array.render(vertices=count)
        width, height = self.width, self.height
        rgb = np.frombuffer(self.frame.read(components=3, attachment=0), np.uint8).reshape(height, width, 3)
        buffer = np.frombuffer(self.frame.read(components=1, attachment=-1, dtype="f4"), np.float32)
        buffer = buffer.reshape(height, width)
        near, far = np.float32(self.near_m), np.float32(self.far_m)
        distance = far * near / (far - (far - near) * buffer)  # the window depth in [0, 1], linearized
        body = None
        if bodies:
            body = np.frombuffer(self.frame.read(components=1, attachment=1, dtype="i4"), np.int32)
            body = body.reshape(height, width).copy()
            body[buffer >= 1.0] = -1
        return rgb, distance, body
