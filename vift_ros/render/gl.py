"""Headless OpenGL rendering of a :class:`~vift_ros.render.world.World` through a KITTI camera (moderngl, EGL).

Pixel convention: OpenCV / KITTI, integer coordinates at pixel centres, ``(0, 0)`` the centre of the top-left pixel,
``pixel ~ P @ [x_cam0; 1]``. GL pixel centres are at ``+0.5``; the projection maps image row ``v`` to framebuffer
row ``v`` (a y flip against GL's usual bottom-up order), so ``glReadPixels`` returns the image top row first. The
fragment shader writes BGR, so the buffer goes straight to ``cv2.imwrite``.
"""
from __future__ import annotations

import moderngl
import numpy as np

from vift_ros.render.world import Material, World

NEAR = 0.25     # m
FAR = 500.0     # m
CULL = 400.0    # m: chunks whose bounding sphere starts farther than this are not drawn

# Within a chunk: what usually hides the most first (depth test rejects the rest before shading); the terrain is
# drawn after all chunks.
DRAW_ORDER = (Material.ROAD, Material.SIDEWALK, Material.KERB, Material.CAR, Material.GLASS, Material.PLAIN,
              Material.TRUNK, Material.CROWN, Material.FACADE, Material.ROOF, Material.MARKER)
# What World.hidden leaves in a chunk: what reaches into the ground (the ground and what stands on it go).
KEPT = (Material.TRUNK, Material.CROWN, Material.FACADE, Material.ROOF)
_MATERIALS = '\n'.join(f'#define M_{m.name} {int(m)}' for m in Material)

VERTEX_SHADER = '''
#version 330
uniform mat4 mvp;
uniform vec3 e1, e2;
in vec3 in_pos;
in vec3 in_nrm;
in vec4 in_col;
in vec4 in_attr;
out vec3 v_pos;
out vec3 v_nrm;
out vec4 v_col;
out vec2 v_uv;
out vec2 v_hz;
flat out float v_id;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_pos = in_pos;
    v_nrm = in_nrm;
    v_col = in_col;
    v_uv = in_attr.yz;
    v_hz = vec2(dot(in_pos, e1), dot(in_pos, e2));
    v_id = in_attr.w;
}
'''

FRAGMENT_SHADER = '''
#version 330
''' + _MATERIALS + '''
#define MAT {material}
uniform sampler2D noise;
uniform vec3 cam_pos, sun_dir, sun_col, amb_col, sky_horizon, gain, asphalt, paint, sidewalk, grass, dirt, leaf, up;
uniform float fog_density, centre_line, tile, half_width;
uniform vec2 dash, noise_offset;
in vec3 v_pos;
in vec3 v_nrm;
in vec4 v_col;
in vec2 v_uv;
in vec2 v_hz;
flat in float v_id;
out vec4 frag;

vec4 tex(vec2 p, float repeat) {{ return texture(noise, p / repeat + noise_offset); }}
float hash(float n) {{ return fract(sin(n * 12.9898 + 4.1414) * 43758.5453); }}
float band(float x, float half_w, float w) {{ return 1.0 - smoothstep(half_w - w, half_w + w, abs(x)); }}

void main() {{
#if MAT == M_MARKER
    frag = vec4(1.0);
#else
    vec3 n = normalize(v_nrm);
    vec2 uv = v_uv;
    vec3 base;
    float shine = 0.0;
#if MAT == M_ROAD
    vec4 fine = tex(v_hz, 7.0);
    vec4 coarse = tex(v_hz, 60.0);
    float crack = tex(v_hz, 23.0).a * smoothstep(0.45, 0.7, coarse.g);
    base = asphalt * (0.75 + 0.5 * fine.r) * (0.7 + 0.6 * coarse.g) * (0.8 + 0.4 * tex(v_hz, 17.0).g);
    base *= mix(1.0, 0.72 + 0.4 * coarse.r, smoothstep(0.68, 0.72, coarse.b));
    base *= 1.0 - 0.6 * crack;
    float dv = fwidth(uv.y);
    float period = dash.x + dash.y;
    float centre = band(uv.y, 0.07, dv) * step(fract(uv.x / period), dash.x / period) * centre_line;
    float edge = band(abs(uv.y) - (half_width - 0.4), 0.07, dv);
    base = mix(base, paint * (0.75 + 0.3 * fine.g), max(centre, edge) * (0.6 + 0.4 * coarse.a));
#elif MAT == M_KERB
    base = sidewalk * 1.08 * (0.8 + 0.35 * tex(vec2(v_hz.x + v_hz.y, uv.y), 3.0).r);
#elif MAT == M_SIDEWALK
    vec2 q = uv / tile;
    vec2 f = abs(fract(q) - 0.5);
    float grout = 1.0 - smoothstep(0.44, 0.47, max(f.x, f.y) + fwidth(q.x) * 0.5);
    float stone = textureLod(noise, floor(q) * 0.0371 + noise_offset, 0.0).g;
    base = sidewalk * (0.8 + 0.35 * tex(v_hz, 5.0).r) * (0.88 + 0.24 * stone) * (1.0 - 0.3 * grout);
    base *= 0.85 + 0.3 * tex(v_hz, 45.0).b;
#elif MAT == M_TERRAIN
    vec4 fine = tex(v_hz, 4.0);
    vec4 big = tex(v_hz, 90.0);
    base = mix(grass, dirt, smoothstep(0.55, 0.75, big.b * 0.8 + fine.g * 0.2));
    base *= (0.65 + 0.6 * fine.r) * (0.8 + 0.4 * tex(v_hz, 17.0).g);
#elif MAT == M_FACADE
    float id = v_id;
    float floor_h = 2.8 + 0.9 * hash(id);
    float spacing = 2.2 + 2.3 * hash(id + 1.0);
    float win_w = 0.32 + 0.3 * hash(id + 2.0);
    float win_h = 0.4 + 0.25 * hash(id + 3.0);
    vec2 cell = vec2(uv.x / spacing, uv.y / floor_h);
    vec2 f = fract(cell) - vec2(0.5, 0.55);
    vec2 dc = fwidth(cell);
    float storeys = step(0.6, uv.y) * step(uv.y, v_col.w - 0.8);
    float window = band(f.x, win_w * 0.5, dc.x) * band(f.y, win_h * 0.5, dc.y) * storeys;
    float frame = band(f.x, win_w * 0.5 + 0.04, dc.x) * band(f.y, win_h * 0.5 + 0.04, dc.y) * storeys - window;
    vec3 wall = v_col.rgb * (0.8 + 0.3 * tex(uv, 6.0).r) * (0.88 + 0.24 * tex(uv + id * 7.0, 40.0).g);
    wall *= 1.0 - 0.25 * step(uv.y, 0.45) - 0.08 * band(f.y + 0.55, 0.03, dc.y);
    float lit = textureLod(noise, floor(cell) * 0.0537 + id * 0.11, 0.0).g;
    vec3 glass = mix(vec3(0.06, 0.08, 0.11), sky_horizon * 0.55, lit * 0.8);
    base = mix(wall, glass, window);
    base = mix(base, vec3(0.85), frame * hash(id + 5.0));
    shine = window * 0.5;
#elif MAT == M_ROOF
    base = mix(vec3(0.22, 0.2, 0.2), v_col.rgb * 0.5, 0.4) * (0.8 + 0.4 * tex(uv, 9.0).r);
#elif MAT == M_TRUNK
    base = v_col.rgb * (0.6 + 0.6 * tex(uv * vec2(4.0, 0.6), 3.0).g);
#elif MAT == M_CROWN
    float h = dot(v_pos, up);
    vec2 p = v_hz + vec2(h, -h) * 0.7;
    base = leaf * v_col.rgb * (0.45 + 0.9 * tex(p, 3.0).r) * (0.75 + 0.5 * tex(p, 11.0).g);
    base *= 0.7 + 0.3 * max(dot(n, up), 0.0);
#elif MAT == M_CAR
    base = v_col.rgb * (0.95 + 0.1 * tex(uv, 5.0).r);
    shine = 0.45;
#elif MAT == M_GLASS
    base = mix(vec3(0.05, 0.06, 0.08), sky_horizon * 0.6, 0.25 + 0.25 * max(dot(n, up), 0.0));
    shine = 0.6;
#else
    base = v_col.rgb * (0.9 + 0.2 * tex(uv, 4.0).r);
#endif
    float diffuse = max(dot(n, sun_dir), 0.0);
    vec3 colour = base * (amb_col * (0.7 + 0.3 * dot(n, up)) + sun_col * diffuse);
#if MAT == M_FACADE || MAT == M_CAR || MAT == M_GLASS
    vec3 view = normalize(cam_pos - v_pos);
    colour += sun_col * pow(max(dot(reflect(-sun_dir, n), view), 0.0), 24.0) * shine;
#endif
    colour = mix(sky_horizon, colour, exp(-length(v_pos - cam_pos) * fog_density));
#if MAT == M_ROAD || MAT == M_KERB || MAT == M_SIDEWALK
    frag = vec4(clamp(colour * gain, 0.0, 1.0).bgr, 1.0);  // alpha 1: the terrain, drawn last, keeps off
#else
    frag = vec4(clamp(colour * gain, 0.0, 1.0).bgr, 0.0);
#endif
#endif
}}
'''

SKY_VERTEX_SHADER = '''
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 1.0, 1.0); }
'''

SKY_FRAGMENT_SHADER = '''
#version 330
uniform sampler2D noise;
uniform mat3 ray;           // world direction of pixel (u, v): ray * (u, v, 1)
uniform vec3 up, e1, e2, sky_zenith, sky_horizon, gain;
uniform float cloud_cover;
uniform vec2 noise_offset;
out vec4 frag;
void main() {
    vec3 dir = normalize(ray * vec3(gl_FragCoord.xy - 0.5, 1.0));
    float e = dot(dir, up);
    vec3 colour = mix(sky_horizon, sky_zenith, pow(clamp(e, 0.0, 1.0), 0.6));
    colour = e < 0.0 ? sky_horizon * (0.92 + 0.4 * e) : colour;
    if (e > 0.01) {
        vec2 p = vec2(dot(dir, e1), dot(dir, e2)) / e * 0.25 + noise_offset;
        float c = texture(noise, p).b * 0.75 + texture(noise, p * 3.1).g * 0.25;
        float cloud = smoothstep(1.0 - cloud_cover, 1.2 - cloud_cover, c) * smoothstep(0.01, 0.12, e);
        colour = mix(colour, vec3(0.93, 0.93, 0.95) * (0.85 + 0.15 * c), cloud * 0.85);
    }
    frag = vec4(clamp(colour * gain, 0.0, 1.0).bgr, 1.0);
}
'''


class ContextError(RuntimeError):
    """No headless OpenGL 3.3 context (EGL) on this machine."""


def create_context() -> moderngl.Context:
    """A standalone headless moderngl context on EGL (Mesa llvmpipe without a GPU)."""
    try:
        return moderngl.create_standalone_context(backend='egl', require=330)
    except Exception as err:  # noqa: BLE001 -- glcontext raises plain Exceptions
        raise ContextError(f'cannot create a headless OpenGL 3.3 context with EGL ({err}); install libegl1 and '
                           'libgl1-mesa-dri (make setup does on Debian/Ubuntu)') from err


def gl_projection(K: np.ndarray, width: int, height: int, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """Clip matrix (4, 4) of camera coordinates (x right, y down, z forward) for intrinsics ``K`` (3, 3), such that
    GL window coordinates are ``(u + 0.5, v + 0.5)`` for the OpenCV pixel ``(u, v) ~ K x`` and depth runs
    ``near`` -> -1, ``far`` -> 1."""
    fx, skew, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    return np.array([
        [2 * fx / width, 2 * skew / width, (2 * cx + 1) / width - 1, 0],
        [0, 2 * fy / height, (2 * cy + 1) / height - 1, 0],
        [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, 1, 0]])


def split_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``P = K [I | t]`` -> (K (3, 3), t (3,)): the camera's intrinsics and its offset from camera 0."""
    K = P[:, :3]
    return K, np.linalg.solve(K, P[:, 3])


def view_matrix(T_world_cam0: np.ndarray, t: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(4, 4) from world coordinates relative to ``origin`` into the camera ``x_cam = x_cam0 + t``."""
    R, C = T_world_cam0[:3, :3], T_world_cam0[:3, 3] - origin
    view = np.eye(4)
    view[:3, :3] = R.T
    view[:3, 3] = t - R.T @ C
    return view


class Renderer:
    """Draws a world through the camera ``P`` (3, 4) of ``calib.txt`` at ``width`` x ``height`` into an
    offscreen framebuffer; :meth:`render` then :meth:`read_into` per frame."""

    def __init__(self, ctx: moderngl.Context, world: World, P: np.ndarray, width: int, height: int) -> None:
        self.ctx, self.world, self.width, self.height = ctx, world, width, height
        self.K, self.t = split_projection(np.asarray(P, float))
        self.projection = gl_projection(self.K, width, height)
        style = world.style
        self.texture = ctx.texture(style.noise.shape[1::-1], 4, np.ascontiguousarray(style.noise).tobytes())
        self.texture.build_mipmaps()
        self.texture.filter = (ctx.LINEAR_MIPMAP_LINEAR, ctx.LINEAR)
        self.texture.repeat_x = self.texture.repeat_y = True
        self.programs = [ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER.format(material=m))
                         for m in Material]
        self.sky = ctx.program(vertex_shader=SKY_VERTEX_SHADER, fragment_shader=SKY_FRAGMENT_SHADER)
        uniforms = {**style.uniforms, 'half_width': float(world.half_width)}
        for program in (*self.programs, self.sky):
            for name, value in uniforms.items():
                if name in program:
                    program[name].value = value
        self.vbo = ctx.buffer(world.vertices.tobytes())
        self.vaos = [self._vertex_array(program) for program in self.programs]
        self.sky_vbo = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], 'f4').tobytes())
        self.sky_vao = ctx.vertex_array(self.sky, [(self.sky_vbo, '2f', 'in_xy')])
        self.fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4)],
                                   depth_attachment=ctx.depth_renderbuffer((width, height)))
        self.planes = self._frustum_planes()

    def _vertex_array(self, program: moderngl.Program) -> moderngl.VertexArray:
        """The world buffer bound to ``program``'s inputs (inputs the compiler dropped are skipped)."""
        layout = (('in_pos', 3), ('in_nrm', 3), ('in_col', 4), ('in_attr', 4))
        used = [name for name, _ in layout if name in program]
        fmt = ' '.join(f'{size}f' if name in used else f'{4 * size}x' for name, size in layout)
        return self.ctx.vertex_array(program, [(self.vbo, fmt, *used)])

    def _frustum_planes(self) -> np.ndarray:
        """Inward unit normals (4, 3) of the image border planes through the camera centre (camera axes)."""
        (fx, _, cx), (_, fy, cy) = self.K[0], self.K[1]
        w, h = self.width, self.height
        planes = np.array([[fx, 0, cx + 0.5], [-fx, 0, w - 0.5 - cx], [0, fy, cy + 0.5], [0, -fy, h - 0.5 - cy]])
        return planes / np.linalg.norm(planes, axis=1, keepdims=True)

    def visible_chunks(self, view: np.ndarray) -> np.ndarray:
        """Chunk indices whose bounding spheres are within CULL and touch the view frustum, nearest first."""
        centres = self.world.spheres[:, :3] @ view[:3, :3].T + view[:3, 3]
        radius = self.world.spheres[:, 3]
        distance = np.linalg.norm(centres, axis=1)
        inside = (distance - radius < CULL) & (centres[:, 2] > NEAR - radius)
        inside &= np.all(centres @ self.planes.T > -radius[:, None], axis=1)
        chunks = np.flatnonzero(inside)
        return chunks[np.argsort(distance[chunks], kind='stable')]

    def render(self, T_world_cam0: np.ndarray, hidden: np.ndarray | None = None) -> None:
        """Draw the frame of camera-0 pose ``T_world_cam0`` (4, 4) into the framebuffer; of the chunks where
        ``hidden`` (K,) is true (``World.hidden`` of the pose) only the KEPT materials."""
        view = view_matrix(T_world_cam0, self.t, self.world.origin)
        mvp = self.projection @ view
        camera = -view[:3, :3].T @ view[:3, 3]
        self.fbo.use()
        self.ctx.viewport = (0, 0, self.width, self.height)
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.depth_func = '<='
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.texture.use(0)
        matrix = mvp.T.astype('f4').tobytes()
        for program in self.programs:
            program['mvp'].write(matrix)
            if 'cam_pos' in program:
                program['cam_pos'].value = tuple(camera)
        chunks = self.visible_chunks(view)
        shown = [c for c in chunks if hidden is None or not hidden[c]]
        for chunk in chunks:
            for material in DRAW_ORDER if chunk in shown else KEPT:
                self._draw(chunk, material)
        # The terrain last, never over road, kerb or sidewalk pixels (alpha 1): another pass's terrain may lie
        # above a road between its vertices; it still hides what objects have below the ground.
        self.ctx.enable(self.ctx.BLEND)
        self.ctx.blend_func = self.ctx.ONE_MINUS_DST_ALPHA, self.ctx.DST_ALPHA
        for chunk in shown:
            self._draw(chunk, Material.TERRAIN)
        self.ctx.disable(self.ctx.BLEND)
        ray = view[:3, :3].T @ np.linalg.inv(self.K)
        self.sky['ray'].write(ray.T.astype('f4').tobytes())
        self.sky_vao.render(self.ctx.TRIANGLES)

    def _draw(self, chunk: int, material: Material) -> None:
        first, count = self.world.ranges[chunk, material]
        if count:
            self.vaos[material].render(self.ctx.TRIANGLES, vertices=int(count), first=int(first))

    def read_into(self, out: np.ndarray) -> None:
        """Copy the framebuffer into ``out`` (height, width, 3) uint8 BGR, C-contiguous (top row first)."""
        self.fbo.read_into(out, components=3, alignment=1)

    def release(self) -> None:
        """Free the GL objects (the context stays)."""
        for obj in (*self.vaos, *self.programs, self.vbo, self.sky_vao, self.sky_vbo, self.sky, self.fbo,
                    self.texture):
            obj.release()
