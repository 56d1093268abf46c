"""Headless OpenGL renderer (moderngl over EGL) with exact colour, depth and label images.

Conventions (they cross into every file that reads our captures):
- Cameras are OpenCV pinhole cameras: x right, y down, z forward; ``K`` maps camera points to pixels whose
  centres sit at integer coordinates, image row 0 at the top.
- ``T_cam_world`` [4,4] maps world points into the camera frame; each drawable carries ``T_world_part``.
- Depth is the camera-frame z of the surface seen at each pixel centre, in metres; 0 where nothing was drawn.
- Labels are per-pixel integers from ``Drawable.label`` (0 = nothing drawn), so the target object's mask is
  ``label == its label`` with occluders removed.

Pixel exactness: OpenGL rasterises a triangle at a pixel when the pixel's centre, at window coordinate
(i + 0.5, j + 0.5), is inside it. Putting (cx + 0.5, cy + 0.5) in the projection and reading the framebuffer
rows without flipping them makes memory row j / column i the OpenCV pixel (i, j), so the images agree with
K[R|t] to the pixel (checked in tests/data/test_render_geometry.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_VERTEX_SHADER = """
#version 330
uniform mat4 u_clip_from_part;
uniform mat4 u_cam_from_part;
in vec3 in_pos;
in vec3 in_nrm;
in vec2 in_uv;
out vec3 v_pos_part;
out vec3 v_nrm_part;
out vec3 v_pos_cam;
out vec3 v_nrm_cam;
out vec2 v_uv;
void main() {
    v_pos_part = in_pos;
    v_nrm_part = in_nrm;
    v_pos_cam = (u_cam_from_part * vec4(in_pos, 1.0)).xyz;
    v_nrm_cam = mat3(u_cam_from_part) * in_nrm;  // rigid transform: the rotation is its own normal matrix
    v_uv = in_uv;
    gl_Position = u_clip_from_part * vec4(in_pos, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform int u_mode;            // 0 uniform albedo, 1 texture by uv, 2 triplanar texture in the part frame
uniform vec3 u_albedo;
uniform sampler2D u_tex;
uniform float u_tex_scale;     // metres covered by one texture repeat (triplanar)
uniform vec3 u_ambient;
uniform int u_nlights;
uniform vec3 u_light_dir[4];   // camera frame, unit vectors pointing towards the light
uniform vec3 u_light_rgb[4];
uniform float u_specular;
uniform float u_shininess;
uniform float u_label;
in vec3 v_pos_part;
in vec3 v_nrm_part;
in vec3 v_pos_cam;
in vec3 v_nrm_cam;
in vec2 v_uv;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_label;
void main() {
    vec3 albedo = u_albedo;
    if (u_mode == 1) {
        albedo *= texture(u_tex, v_uv).rgb;
    } else if (u_mode == 2) {
        vec3 w = pow(abs(normalize(v_nrm_part)), vec3(4.0));
        w /= (w.x + w.y + w.z);
        vec3 p = v_pos_part / u_tex_scale;
        // skip planes with negligible weight: a software rasteriser pays for every texture fetch
        vec3 t = vec3(0.0);
        if (w.x > 0.01) t += w.x * texture(u_tex, p.yz).rgb;
        if (w.y > 0.01) t += w.y * texture(u_tex, p.xz).rgb;
        if (w.z > 0.01) t += w.z * texture(u_tex, p.xy).rgb;
        albedo *= t / max(dot(w, vec3(greaterThan(w, vec3(0.01)))), 1e-6);
    }
    vec3 n = normalize(v_nrm_cam);
    vec3 to_eye = normalize(-v_pos_cam);
    if (dot(n, to_eye) < 0.0) n = -n;  // two-sided lighting: open meshes and planes seen from behind
    vec3 rgb = u_ambient * albedo;
    for (int i = 0; i < u_nlights; ++i) {
        float lambert = max(dot(n, u_light_dir[i]), 0.0);
        vec3 h = normalize(u_light_dir[i] + to_eye);
        float spec = lambert > 0.0 ? pow(max(dot(n, h), 0.0), u_shininess) : 0.0;
        rgb += u_light_rgb[i] * (albedo * lambert + u_specular * spec);
    }
    out_color = vec4(clamp(rgb, 0.0, 1.0), 1.0);
    out_label = u_label;
}
"""


@dataclass(eq=False)
class Mesh:
    """Triangle mesh in its own part frame (metres).

    vertices [V,3] float32, normals [V,3] float32 (unit), uvs [V,2] float32 (OBJ convention: v = 0 at the
    image's bottom row), faces [F,3] int32. Compared by identity so the renderer can cache its GPU buffers.
    """

    vertices: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"Mesh.vertices must be [V,3] with V > 0, got shape {v.shape}")
        if np.shape(self.normals) != v.shape:
            raise ValueError(f"Mesh.normals must match vertices {v.shape}, got {np.shape(self.normals)}")
        if np.shape(self.uvs) != (len(v), 2):
            raise ValueError(f"Mesh.uvs must be [{len(v)},2], got {np.shape(self.uvs)}")
        f = np.asarray(self.faces)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"Mesh.faces must be [F,3] with F > 0, got shape {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"Mesh.faces index outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
        self.vertices = v.astype(np.float32)
        self.normals = np.asarray(self.normals, np.float32)
        self.uvs = np.asarray(self.uvs, np.float32)
        self.faces = f.astype(np.int32)


@dataclass(frozen=True, eq=False)
class Material:
    """Surface appearance: ``mode`` is 'uniform', 'uv' or 'triplanar'.

    albedo: RGB in [0,1] (multiplies the texture); texture: uint8 [h,w,3] image, row 0 at the top (needed
    for 'uv' and 'triplanar'); tex_scale: metres per texture repeat for 'triplanar'.
    """

    mode: str = "uniform"
    albedo: tuple[float, float, float] = (0.8, 0.8, 0.8)
    texture: np.ndarray | None = None
    tex_scale: float = 0.1
    specular: float = 0.05
    shininess: float = 32.0

    def __post_init__(self) -> None:
        if self.mode not in ("uniform", "uv", "triplanar"):
            raise ValueError(f"Material.mode must be 'uniform', 'uv' or 'triplanar', got {self.mode!r}")
        if self.mode != "uniform":
            t = self.texture
            if t is None or t.dtype != np.uint8 or t.ndim != 3 or t.shape[2] != 3:
                got = None if t is None else (t.shape, t.dtype)
                raise ValueError(f"Material mode {self.mode!r} needs a uint8 [h,w,3] texture, got {got}")


@dataclass(frozen=True)
class Drawable:
    """One mesh placed in the world: ``T_world_part`` [4,4] maps part points to world points."""

    mesh: Mesh
    material: Material
    T_world_part: np.ndarray = field(default_factory=lambda: np.eye(4))
    label: int = 0


@dataclass(frozen=True)
class Lighting:
    """Ambient RGB plus up to four directional lights (world-frame unit directions towards the light, RGB)."""

    ambient: tuple[float, float, float] = (0.35, 0.35, 0.35)
    directions: tuple[tuple[float, float, float], ...] = ((0.3, -0.4, 0.87),)
    colors: tuple[tuple[float, float, float], ...] = ((0.7, 0.7, 0.7),)

    def __post_init__(self) -> None:
        if len(self.directions) != len(self.colors) or len(self.directions) > 4:
            raise ValueError(f"Lighting needs as many colours as directions (at most 4), got "
                             f"{len(self.directions)} directions and {len(self.colors)} colours")


@dataclass(frozen=True)
class RenderOutput:
    """color uint8 [H,W,3]; depth float32 [H,W] camera z in metres (0 = nothing); label int32 [H,W].

    depth and label are None for a colour-only render (``Renderer.render(..., color_only=True)``).
    """

    color: np.ndarray
    depth: np.ndarray | None
    label: np.ndarray | None


def gl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL clip-from-camera matrix [4,4] for an OpenCV camera K [3,3] (x right, y down, z forward).

    Window x = fx·x/z + cx + 0.5 (pixel centres at i + 0.5); rows are read back unflipped, so window y
    = fy·y/z + cy + 0.5 too. Depth: z_ndc = (f+n)/(f-n) - 2fn/((f-n)·z), -1 at the near and +1 at the far plane.
    """
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be [3,3], got shape {K.shape}")
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = 2.0 * skew / width
    P[0, 2] = 2.0 * (cx + 0.5) / width - 1.0
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def linearize_depth(d_window: np.ndarray, near: float, far: float) -> np.ndarray:
    """Camera z in metres [H,W] from depth-buffer values in [0,1]; 0 where the buffer kept its clear value 1."""
    # In place, in float64, with the operations of z = 2fn / ((f+n) - (2d-1)(f-n)) in this order.
    z = d_window.astype(np.float64)
    z *= 2.0
    z -= 1.0
    z *= far - near
    np.subtract(far + near, z, out=z)
    np.divide(2.0 * far * near, z, out=z)
    z[d_window >= 1.0] = 0.0
    return z.astype(np.float32)


def supersampled_K(K: np.ndarray, factor: int) -> np.ndarray:
    """K [3,3] of the same camera on a grid ``factor`` times finer (pixel centres stay at integers)."""
    S = np.array([[factor, 0, 0.5 * (factor - 1)], [0, factor, 0.5 * (factor - 1)], [0, 0, 1.0]])
    return S @ np.asarray(K, np.float64)


class Renderer:
    """Owns one standalone EGL context; renders lists of drawables through OpenCV cameras.

    GPU buffers and textures are cached per Mesh / texture array (by identity) until ``release()``.
    """

    def __init__(self) -> None:
        import moderngl  # heavy and needs EGL: imported only when a renderer is made

        self._gl = moderngl
        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as err:  # the message names the missing piece (libEGL, a driver)
            raise RuntimeError(f"could not create a headless EGL OpenGL context: {err}") from err
        self.prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self._vaos: dict[Mesh, object] = {}
        self._textures: dict[int, tuple[np.ndarray, object]] = {}
        self._targets: dict[tuple[int, int], tuple] = {}
        white = np.full((1, 1, 3), 255, np.uint8)
        self._white = self._texture(white)

    def release(self) -> None:
        """Free every GPU object and the context."""
        self.ctx.release()
        self._vaos.clear()
        self._textures.clear()
        self._targets.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _vao(self, mesh: Mesh):
        if mesh not in self._vaos:
            data = np.concatenate([mesh.vertices, mesh.normals, mesh.uvs], axis=1).astype(np.float32)
            vbo = self.ctx.buffer(data.tobytes())
            ibo = self.ctx.buffer(mesh.faces.astype(np.int32).tobytes())
            self._vaos[mesh] = self.ctx.vertex_array(
                self.prog, [(vbo, "3f 3f 2f", "in_pos", "in_nrm", "in_uv")], index_buffer=ibo, index_element_size=4)
        return self._vaos[mesh]

    def _texture(self, image: np.ndarray):
        key = id(image)
        if key not in self._textures:
            h, w = image.shape[:2]
            # GL texture row 0 is v = 0, the image's bottom row in the OBJ convention: upload flipped.
            tex = self.ctx.texture((w, h), 3, np.ascontiguousarray(np.flipud(image)).tobytes())
            tex.repeat_x = tex.repeat_y = True
            tex.build_mipmaps()
            tex.filter = (self._gl.LINEAR_MIPMAP_LINEAR, self._gl.LINEAR)
            self._textures[key] = (image, tex)  # keep the array alive so its id is not reused
        return self._textures[key][1]

    def _target(self, width: int, height: int):
        if (width, height) not in self._targets:
            color = self.ctx.texture((width, height), 4)
            label = self.ctx.texture((width, height), 1, dtype="f4")
            depth = self.ctx.depth_texture((width, height))  # not multisampled: exact per-pixel depth
            fbo = self.ctx.framebuffer(color_attachments=[color, label], depth_attachment=depth)
            # clears the label attachment alone (the main framebuffer's clear writes the background colour)
            label_fbo = self.ctx.framebuffer(color_attachments=[label])
            self._targets[(width, height)] = (fbo, label_fbo, color, label, depth)
        return self._targets[(width, height)]

    def render(self, drawables: list[Drawable], K: np.ndarray, T_cam_world: np.ndarray, size: tuple[int, int],
               lighting: Lighting, *, near: float = 0.02, far: float = 20.0,
               background: tuple[float, float, float] = (0.0, 0.0, 0.0), supersample: int = 1,
               color_only: bool = False) -> RenderOutput:
        """Render ``drawables`` seen by camera K [3,3] at pose T_cam_world [4,4] into images of size (W, H).

        supersample > 1 renders the colour on a finer grid and averages blocks (anti-aliasing); depth and
        labels always come from one sample at each pixel centre. color_only: skip reading back depth and
        labels (returned as None); the colour is the same.
        """
        width, height = int(size[0]), int(size[1])
        T = np.asarray(T_cam_world, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_cam_world must be [4,4], got shape {T.shape}")
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {size}")
        # Make this renderer's context current for the draw: another Renderer made (or released) since
        # would otherwise receive these GL calls (or leave none current: a crash inside the driver).
        with self.ctx:
            return self._render(drawables, K, T, width, height, lighting, near, far, background, supersample,
                                color_only)

    def _render(self, drawables, K, T, width, height, lighting, near, far, background, supersample, color_only):
        if supersample > 1:
            depth, label = (None, None) if color_only else self._pass(
                drawables, K, T, width, height, lighting, near, far, background, color=False)[1:]
            s = supersample
            fine, _, _ = self._pass(drawables, supersampled_K(K, s), T, width * s, height * s, lighting, near, far,
                                    background, depth=False)
            import cv2

            # INTER_AREA with an integer factor is the mean over each s x s block
            color = cv2.resize(fine, (width, height), interpolation=cv2.INTER_AREA)
        else:
            color, depth, label = self._pass(drawables, K, T, width, height, lighting, near, far, background,
                                             depth=not color_only)
        return RenderOutput(color=color, depth=depth, label=label)

    def _pass(self, drawables, K, T_cam_world, width, height, lighting, near, far, background, *,
              color: bool = True, depth: bool = True):
        """One draw of the scene; returns (color or None, depth or None, label or None) as asked."""
        fbo, label_fbo, color_tex, label_tex, depth_tex = self._target(width, height)
        fbo.use()
        fbo.viewport = (0, 0, width, height)
        self.ctx.enable(self._gl.DEPTH_TEST)
        self.ctx.disable(self._gl.CULL_FACE)  # unflipped rows mirror the winding; depth test resolves faces
        fbo.clear(*background, 1.0, depth=1.0)
        # The label attachment must be cleared to 0 separately from the colour clear value.
        label_fbo.clear(0.0, 0.0, 0.0, 0.0)
        fbo.use()
        P = gl_projection(K, width, height, near, far)
        R_cam_world = T_cam_world[:3, :3]
        dirs = [R_cam_world @ (np.asarray(d, float) / np.linalg.norm(d)) for d in lighting.directions]
        n = len(dirs)
        self.prog["u_ambient"].value = tuple(float(c) for c in lighting.ambient)
        self.prog["u_nlights"].value = n
        if n:
            pad = [(0.0, 0.0, 1.0)] * (4 - n)
            self.prog["u_light_dir"].value = [tuple(map(float, d)) for d in dirs] + pad
            self.prog["u_light_rgb"].value = [tuple(map(float, c)) for c in lighting.colors] + [(0.0, 0.0, 0.0)] * (4 - n)
        for item in drawables:
            T_cam_part = T_cam_world @ np.asarray(item.T_world_part, np.float64)
            # GL matrices are column-major: write the transposes.
            self.prog["u_cam_from_part"].write(T_cam_part.T.astype(np.float32).tobytes())
            self.prog["u_clip_from_part"].write((P @ T_cam_part).T.astype(np.float32).tobytes())
            mat = item.material
            self.prog["u_mode"].value = {"uniform": 0, "uv": 1, "triplanar": 2}[mat.mode]
            self.prog["u_albedo"].value = tuple(float(c) for c in mat.albedo)
            self.prog["u_tex_scale"].value = float(mat.tex_scale)
            self.prog["u_specular"].value = float(mat.specular)
            self.prog["u_shininess"].value = float(mat.shininess)
            self.prog["u_label"].value = float(item.label)
            tex = self._white if mat.texture is None else self._texture(mat.texture)
            tex.use(location=0)
            self.prog["u_tex"].value = 0
            self._vao(item.mesh).render(self._gl.TRIANGLES)
        rgb = lab = z = None
        if color:
            rgba = np.frombuffer(color_tex.read(), np.uint8).reshape(height, width, 4)
            rgb = np.ascontiguousarray(rgba[..., :3])
        if depth:
            lab = np.rint(np.frombuffer(label_tex.read(), np.float32).reshape(height, width)).astype(np.int32)
            z = linearize_depth(np.frombuffer(depth_tex.read(), np.float32).reshape(height, width), near, far)
        return rgb, z, lab
