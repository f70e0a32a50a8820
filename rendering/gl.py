"""OpenGL plumbing: one standalone EGL context per process, shaders, projection matrices.

Pixel conventions. OpenCV puts the centre of pixel (i, j) at (u, v) = (i, j); OpenGL
puts it at window coordinates (x0 + i + 0.5, y0 + j + 0.5) of a viewport at (x0, y0).
:func:`projection_from_intrinsics` maps a point (X, Y, Z) of the OpenCV camera frame
(x right, y down, z forward) straight to clip coordinates so that

    x_ndc = 2 (u + 0.5) / W - 1,  u = fx X / Z + cx
    y_ndc = 2 (v + 0.5) / H - 1,  v = fy Y / Z + cy

i.e. the +0.5 of OpenGL's pixel corners is folded into the principal point. y is
*not* flipped: image row v is framebuffer row v counted from the bottom, which is
row v of the array that ``glReadPixels`` returns (it reads bottom row first), so the
read-back array is the OpenCV image without any flip. The price is a mirrored
winding (a face counter-clockwise seen from outside is clockwise in the window), so
culling, where used, keeps clockwise fronts.
"""

from __future__ import annotations

import numpy as np

_CTX = None

MISSING_EGL_HELP = (
    "could not create an OpenGL context with moderngl's standalone EGL backend "
    "(headless, no display needed). Install the system libraries: on Debian/Ubuntu "
    "`sudo apt-get install -y libegl1 libgl1-mesa-dri libegl-mesa0 libgbm1` "
    "(Mesa's llvmpipe software rasteriser is used when there is no GPU); "
    "`bash scripts/setup.sh` (README, set-up) installs them."
)


class EGLUnavailableError(RuntimeError):
    """The standalone EGL context could not be created (missing system libraries)."""


def get_context():
    """The process-wide moderngl standalone context (``backend="egl"``), created once.

    Raises
    ------
    EGLUnavailableError
        With the list of system packages to install.
    """
    global _CTX
    if _CTX is None:
        try:
            import moderngl

            _CTX = moderngl.create_standalone_context(backend="egl", require=330)
        except Exception as e:  # noqa: BLE001 - any failure here means no usable EGL
            raise EGLUnavailableError(f"{MISSING_EGL_HELP} (underlying error: {e})") from e
    return _CTX


def projection_from_intrinsics(fx: float, fy: float, cx: float, cy: float, width: int,
                               height: int, near: float, far: float) -> np.ndarray:
    """OpenGL projection (4, 4) for an OpenCV pinhole camera, pixel centres handled.

    Maps camera-frame points (X, Y, Z), Z forward, to clip coordinates with
    ``w_clip = Z`` and the NDC depth ``(f + n) / (f - n) - 2 f n / ((f - n) Z)``
    (-1 at Z = near, +1 at Z = far). See the module docstring for the x/y rows.
    """
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 2.0 * (cx + 0.5) / width - 1.0
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def gl_mat4(M: np.ndarray) -> bytes:
    """A 4x4 matrix as the column-major float32 bytes a GLSL ``mat4`` uniform expects."""
    return np.asarray(M, dtype=np.float32).T.copy().tobytes()


def gl_mat3(M: np.ndarray) -> bytes:
    """A 3x3 matrix as column-major float32 bytes (GLSL ``mat3``)."""
    return np.asarray(M, dtype=np.float32).T.copy().tobytes()


# Pass 1: the scene through a pinhole camera. Radiance of a Lambertian surface:
# albedo * texture * (ambient + directional * max(0, n . l)) * light colour; a negative
# albedo marks an emitter (an LED) of radiance -albedo.
SCENE_VS = """
#version 330
uniform mat4 mvp;        // P * T_c_w * T_w_b (clip from body)
uniform mat3 R_w_b;      // normals body -> world
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv; in float in_layer; in float in_albedo;
out vec3 v_nrm; out vec2 v_uv; flat out float v_layer; out float v_albedo;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_nrm = R_w_b * in_nrm; v_uv = in_uv; v_layer = in_layer; v_albedo = in_albedo;
}
"""

SCENE_FS = """
#version 330
uniform sampler2DArray tags;
uniform vec3 light_dir;  // unit, towards the light, world frame
uniform float ambient; uniform float directional;
uniform vec3 light_rgb;  // light colour, (1, 1, 1) white
uniform int gray;        // 1: write BT.601 luma to every channel (read back as R only)
in vec3 v_nrm; in vec2 v_uv; flat in float v_layer; in float v_albedo;
out vec4 frag;
void main() {
    float shade = ambient + directional * max(dot(normalize(v_nrm), light_dir), 0.0);
    vec3 c = texture(tags, vec3(v_uv, v_layer)).rgb * v_albedo * shade * light_rgb;
    if (v_albedo < 0.0) c = vec3(-v_albedo);  // emissive (an LED): radiance -albedo
    if (gray == 1) c = vec3(dot(c, vec3(0.299, 0.587, 0.114)));
    frag = vec4(c, 1.0);
}
"""

# Planes (table, calibration board) are flat: one normal per draw, so the Lambertian
# shade is computed once per vertex and passed flat (the provoking vertex's value,
# exactly), not per fragment; on llvmpipe the table is most of the shaded texels.
PLANE_VS = """
#version 330
uniform mat4 mvp; uniform mat3 R_w_b;
uniform vec3 light_dir; uniform float ambient; uniform float directional;
uniform float two_sided;
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv;
flat out float v_shade; out vec2 v_uv;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    float d = dot(normalize(R_w_b * in_nrm), light_dir);
    d = two_sided > 0.5 ? abs(d) : max(d, 0.0);
    v_shade = ambient + directional * d;
    v_uv = in_uv;
}
"""

PLANE_FS = """
#version 330
uniform sampler2D tex;
uniform vec3 light_rgb;  // light colour, (1, 1, 1) white
uniform int gray;
flat in float v_shade; in vec2 v_uv;
out vec4 frag;
void main() {
    vec3 c = texture(tex, v_uv).rgb * v_shade * light_rgb;
    if (gray == 1) c = vec3(dot(c, vec3(0.299, 0.587, 0.114)));
    frag = vec4(c, 1.0);
}
"""

# Image formation (distortion remap, box filter, blur average, vignetting) runs on the
# CPU with cv2.remap / cv2.resize (rendering.imaging.form_image). A GPU resample pass
# was measured first: on llvmpipe its dependent texture fetches cost 8 ms (constant
# loops) to 90 ms (uniform-bounded loops) per QVGA camera against ~1-2 ms for
# cv2.remap with fixed-point maps, so the GPU only rasterises.
