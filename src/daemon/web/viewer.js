// The relighting viewer: a finished session's fitted maps (normal, albedo, F0,
// roughness, and each pixel's point on the surface) as float textures, rendered by a
// WebGL2 shader of the same model the reconstruction fitted (src/reconstruct/model.rs,
// `terms`; radiance as src/reconstruct/relight.rs gives it), under a point light the
// operator drags. The same light through `/relight?...&white=` renders the same image
// on the daemon; the browser test compares the two.

const VERTEX = `#version 300 es
in vec2 corner;
void main() { gl_Position = vec4(corner, 0.0, 1.0); }`;

const FRAGMENT = `#version 300 es
precision highp float;
precision highp sampler2D;
uniform sampler2D uPoint;        // surface point xyz (metres, world), valid
uniform sampler2D uNormalF0;     // unit normal xyz, F0
uniform sampler2D uAlbedoRough;  // albedo rgb (linear), roughness sigma
uniform vec3 uLight;             // point light position, world frame
uniform vec3 uCamera;
uniform float uIntensity;        // W/sr
uniform float uWhite;            // radiance shown as white
uniform int uModel;              // 0: the paper's Eq. 7, 1: microfacet
out vec4 outColor;
const float PI = 3.141592653589793;

// Unpolarised Fresnel reflectance of a dielectric with normal-incidence reflectance f0.
float dielectric(float c, float f0) {
  float r = sqrt(clamp(f0, 0.0, 0.999999));
  float eta = (1.0 + r) / (1.0 - r);
  c = clamp(c, 0.0, 1.0);
  float g = sqrt(eta * eta - 1.0 + c * c);
  float a = (g - c) / (g + c);
  float b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0);
  return 0.5 * a * a * (1.0 + b * b);
}
float beckmann(float c, float m) {
  float c2 = c * c;
  float tan2 = (1.0 - c2) / c2;
  return exp(-tan2 / (m * m)) / (PI * m * m * c2 * c2);
}
float smithG1(float c, float m) {
  float s = sqrt(max(1.0 - c * c, 0.0));
  if (s == 0.0) return 1.0;
  float a = c / (m * s);
  if (a >= 1.6) return 1.0;
  return (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a);
}
float srgb(float x) {
  x = clamp(x, 0.0, 1.0);
  return x <= 0.0031308 ? 12.92 * x : 1.055 * pow(x, 1.0 / 2.4) - 0.055;
}
void main() {
  ivec2 size = textureSize(uPoint, 0);
  ivec2 p = ivec2(int(gl_FragCoord.x), size.y - 1 - int(gl_FragCoord.y));
  vec4 point = texelFetch(uPoint, p, 0);
  if (point.w < 0.5) { outColor = vec4(0.0, 0.0, 0.0, 1.0); return; }
  vec4 nf = texelFetch(uNormalF0, p, 0);
  vec4 ar = texelFetch(uAlbedoRough, p, 0);
  vec3 n = normalize(nf.xyz);
  float f0 = nf.w, sigma = ar.w;
  vec3 toLight = uLight - point.xyz;
  float r2 = dot(toLight, toLight);
  vec3 l = toLight / sqrt(r2);
  vec3 v = normalize(uCamera - point.xyz);
  float cl = dot(n, l), cv = dot(n, v);
  vec3 radiance = vec3(0.0);
  if (cl > 0.0 && cv > 0.0) {
    vec3 h = normalize(l + v);
    float ch = clamp(dot(n, h), -1.0, 1.0);
    float diffuse, specular;
    if (uModel == 0) {
      float x = acos(ch) / sigma;
      diffuse = (1.0 - f0) * cl;
      specular = f0 * exp(-x * x) / (4.0 * sigma * sigma * cv);
    } else {
      float f = dielectric(max(dot(v, h), 0.0), f0);
      float g = smithG1(cl, sigma) * smithG1(cv, sigma);
      specular = ch > 0.0 ? PI * f * beckmann(ch, sigma) * g / (4.0 * cv) : 0.0;
      diffuse = (1.0 - dielectric(cl, f0)) * (1.0 - dielectric(cv, f0)) / (1.0 - f0) * cl;
    }
    radiance = (diffuse * ar.rgb + specular) * (uIntensity / r2) / PI;
  }
  vec3 shown = radiance / uWhite;
  outColor = vec4(srgb(shown.r), srgb(shown.g), srgb(shown.b), 1.0);
}`;

// The highest zenith angle a drag reaches, degrees: the rim of the canvas.
const MAX_ZENITH_DEG = 80;

const add = (a, b) => a.map((v, i) => v + b[i]);
const scale = (a, k) => a.map((v) => v * k);
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const normalize = (a) => scale(a, 1 / Math.hypot(...a));

// Parse `/model`: a u32 header length, the JSON header, three RGBA f32 textures.
export function parseModel(buffer) {
  const length = new DataView(buffer).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, length)));
  const texels = header.width * header.height * 4;
  const offset = 4 + length;
  const textures = [0, 1, 2].map((k) => new Float32Array(buffer, offset + k * texels * 4, texels));
  return { header, textures };
}

export class Viewer {
  constructor(canvas, dot) {
    this.canvas = canvas;
    this.dot = dot;
    this.exposure = 1;
    const gl = canvas.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error('this browser has no WebGL2: the relighting viewer needs it');
    this.gl = gl;
    this.program = program(gl, VERTEX, FRAGMENT);
    const corners = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, corners);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
    const at = gl.getAttribLocation(this.program, 'corner');
    gl.enableVertexAttribArray(at);
    gl.vertexAttribPointer(at, 2, gl.FLOAT, false, 0, 0);
    canvas.addEventListener('pointerdown', (e) => {
      canvas.setPointerCapture(e.pointerId);
      this.dragging = true;
      this.drag(e);
    });
    canvas.addEventListener('pointermove', (e) => this.dragging && this.drag(e));
    const stop = () => { this.dragging = false; };
    canvas.addEventListener('pointerup', stop);
    canvas.addEventListener('pointercancel', stop);
  }

  // Show a model from `parseModel`, lit from straight above the centre.
  show({ header, textures }) {
    const gl = this.gl;
    this.header = header;
    this.canvas.width = header.width;
    this.canvas.height = header.height;
    gl.viewport(0, 0, header.width, header.height);
    (this.textures || []).forEach((t) => gl.deleteTexture(t));
    this.textures = textures.map((data) => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, header.width, header.height, 0, gl.RGBA, gl.FLOAT, data);
      return t;
    });
    // The surface's own axes: across the canvas to the right, and up it.
    const n = normalize(header.surface_normal);
    const right = normalize(cross([0, 1, 0], n));
    this.axes = { n, right, up: cross(n, right) };
    this.setAngles(0, 0);
  }

  // Put the light at `zenithDeg` from the surface normal and `azimuthDeg` round it
  // (0: to the right, 90: up), at the stack's lights' distance from the centre.
  setAngles(azimuthDeg, zenithDeg) {
    const { n, right, up } = this.axes;
    const az = (azimuthDeg * Math.PI) / 180;
    const zen = (zenithDeg * Math.PI) / 180;
    const dir = add(add(scale(right, Math.sin(zen) * Math.cos(az)), scale(up, Math.sin(zen) * Math.sin(az))), scale(n, Math.cos(zen)));
    this.angles = { azimuthDeg, zenithDeg };
    this.light = add(this.header.centre, scale(dir, this.header.light_distance));
    const r = zenithDeg / MAX_ZENITH_DEG;
    this.dot.style.left = `${50 + 50 * r * Math.cos(az)}%`;
    this.dot.style.top = `${50 - 50 * r * Math.sin(az)}%`;
    this.render();
    this.canvas.dispatchEvent(new CustomEvent('light', { detail: this.state() }));
  }

  // A pointer over the canvas: its offset from the centre is the light's direction.
  drag(e) {
    const box = this.canvas.getBoundingClientRect();
    const x = ((e.clientX - box.left) / box.width) * 2 - 1;
    const y = 1 - ((e.clientY - box.top) / box.height) * 2;
    const r = Math.min(1, Math.hypot(x, y));
    this.setAngles((Math.atan2(y, x) * 180) / Math.PI, r * MAX_ZENITH_DEG);
  }

  setExposure(stops) {
    this.exposure = 2 ** stops;
    this.render();
  }

  // The radiance shown as white: the daemon's white point for the default light,
  // scaled by the exposure.
  white() {
    return this.header.white / this.exposure;
  }

  render() {
    const gl = this.gl;
    const h = this.header;
    gl.useProgram(this.program);
    ['uPoint', 'uNormalF0', 'uAlbedoRough'].forEach((name, unit) => {
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(gl.TEXTURE_2D, this.textures[unit]);
      gl.uniform1i(gl.getUniformLocation(this.program, name), unit);
    });
    gl.uniform3fv(gl.getUniformLocation(this.program, 'uLight'), this.light);
    gl.uniform3fv(gl.getUniformLocation(this.program, 'uCamera'), h.camera);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uIntensity'), h.intensity ?? 1);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uWhite'), this.white());
    gl.uniform1i(gl.getUniformLocation(this.program, 'uModel'), h.model === 'microfacet' ? 1 : 0);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
  }

  // The light now, and the white it is shown against.
  state() {
    const { width, height } = this.header;
    return { light: this.light, ...this.angles, white: this.white(), width, height };
  }

  // What the canvas shows: RGBA bytes, rows from the top.
  pixels() {
    const gl = this.gl;
    const { width, height } = this.header;
    const bottomUp = new Uint8Array(width * height * 4);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, bottomUp);
    const rows = new Uint8Array(bottomUp.length);
    for (let y = 0; y < height; y++) {
      rows.set(bottomUp.subarray((height - 1 - y) * width * 4, (height - y) * width * 4), y * width * 4);
    }
    return rows;
  }
}

function program(gl, vertex, fragment) {
  const shader = (kind, text) => {
    const s = gl.createShader(kind);
    gl.shaderSource(s, text);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(s)}`);
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, shader(gl.VERTEX_SHADER, vertex));
  gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fragment));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`shader link: ${gl.getProgramInfoLog(p)}`);
  return p;
}
