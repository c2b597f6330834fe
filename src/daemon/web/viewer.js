// The relighting viewer: a finished session's fitted maps (normal, albedo, F0,
// roughness, and each pixel's point on the surface) as float textures, rendered by a
// WebGL2 shader of the same model the reconstruction fitted (src/reconstruct/model.rs,
// `terms`; radiance as src/reconstruct/relight.rs gives it), under a point light the
// operator drags. The same light through `/relight?...&white=` renders the same image
// on the daemon; the browser test compares the two.
//
// The enhancement modes (crates/reconstruct/src/enhance.rs has the formulas and what
// RTIViewer does) are the same math: `specular` (a grey Blinn-Phong lobe on the
// fitted normals), `diffuse-gain` (the Lambertian response's fall-off from the normal
// scaled by the gain), `unsharp` (the normals less their Gaussian blur, scaled and
// added back, computed here in JavaScript as `enhance::unsharp_normals` does, then the
// fitted model), `raking` (the light at a low elevation, exposure 1/cos of its
// incidence at the centre). `/relight?mode=...` renders each on the daemon.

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
uniform int uModel;              // 0: the paper's Eq. 7, 1: microfacet, 2: Ward
uniform sampler2D uSharp;        // mode 3: the unsharp-masked normals xyz
uniform int uMode;               // 0 plain, 1 specular, 2 diffuse gain, 3 unsharp, 4 raking
uniform float uKd, uKs, uExponent, uGain; // specular; diffuse gain
uniform float uExposureGain;     // raking: 1 / cos of the light's incidence at the centre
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
  vec3 n = normalize(uMode == 3 ? texelFetch(uSharp, p, 0).xyz : nf.xyz);
  float f0 = nf.w, sigma = ar.w;
  vec3 toLight = uLight - point.xyz;
  float r2 = dot(toLight, toLight);
  vec3 l = toLight / sqrt(r2);
  vec3 v = normalize(uCamera - point.xyz);
  float cl = dot(n, l), cv = dot(n, v);
  vec3 radiance = vec3(0.0);
  if (cl > 0.0 && cv > 0.0 && uMode == 1) {
    // Specular enhancement: (n.l) (kd albedo + ks (n.h)^exponent), no colour at kd 0.
    float ch = clamp(dot(n, normalize(l + v)), 0.0, 1.0);
    float lobe = uKs * pow(ch, uExponent);
    radiance = cl * (uKd * ar.rgb + lobe) * (uIntensity / r2) / PI;
  } else if (cl > 0.0 && cv > 0.0 && uMode == 2) {
    // Diffuse gain: albedo max(0, 1 - gain (1 - n.l)).
    radiance = ar.rgb * max(0.0, 1.0 - uGain * (1.0 - cl)) * (uIntensity / r2) / PI;
  } else if (cl > 0.0 && cv > 0.0) {
    vec3 h = normalize(l + v);
    float ch = clamp(dot(n, h), -1.0, 1.0);
    float diffuse, specular;
    if (uModel == 0) {
      float x = acos(ch) / sigma;
      diffuse = (1.0 - f0) * cl;
      specular = f0 * exp(-x * x) / (4.0 * sigma * sigma * cv);
    } else if (uModel == 2) {
      // Ward (ward-bump's lobe): f0 is rho_s and sigma alpha.
      float c2 = max(ch, 0.0) * max(ch, 0.0);
      float tan2 = (1.0 - c2) / max(c2, 1e-30);
      diffuse = cl;
      specular = ch > 0.0 ? f0 * exp(-tan2 / (sigma * sigma)) / (4.0 * sigma * sigma) * sqrt(cl / cv) : 0.0;
    } else {
      float f = dielectric(max(dot(v, h), 0.0), f0);
      float g = smithG1(cl, sigma) * smithG1(cv, sigma);
      specular = ch > 0.0 ? PI * f * beckmann(ch, sigma) * g / (4.0 * cv) : 0.0;
      diffuse = (1.0 - dielectric(cl, f0)) * (1.0 - dielectric(cv, f0)) / (1.0 - f0) * cl;
    }
    radiance = (diffuse * ar.rgb + specular) * (uIntensity / r2) / PI * uExposureGain;
  }
  vec3 shown = radiance / uWhite;
  outColor = vec4(srgb(shown.r), srgb(shown.g), srgb(shown.b), 1.0);
}`;

// The highest zenith angle a drag reaches, degrees: the rim of the canvas.
const MAX_ZENITH_DEG = 80;

// sin 1 deg: the smallest cosine of incidence the raking exposure divides by
// (enhance::raking_exposure).
const MIN_INCIDENCE_COS = 0.01745240643728351;

const add = (a, b) => a.map((v, i) => v + b[i]);
const sub = (a, b) => a.map((v, i) => v - b[i]);
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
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

// The unsharp-masked normals, as `enhance::unsharp_normals` makes them (the same sums
// in the same order, in doubles): each valid texel's normal n, normalised; n̄ its blur by
// a Gaussian of sigma `radius` texels (weights exp(-k^2 / 2 sigma^2) for |k| <= ceil(3
// sigma), along rows then columns, over valid texels only, divided by the weights'
// sum, normalised); n' = normalize(n + gain (n - n̄)). RGBA f32, zero where invalid.
// Where the model is sampled every `step` pixels the page gives radius / step.
export function unsharpNormals(pointValid, normalF0, width, height, radius, gain) {
  const texels = width * height;
  const reach = Math.ceil(3 * radius);
  const weights = [];
  for (let k = -reach; k <= reach; k++) weights.push(Math.exp(-(k * k) / (2 * radius * radius)));
  const valid = new Uint8Array(texels);
  const n = new Float64Array(texels * 3);
  for (let t = 0; t < texels; t++) {
    if (!(pointValid[t * 4 + 3] >= 0.5)) continue;
    valid[t] = 1;
    const x = normalF0[t * 4]; const y = normalF0[t * 4 + 1]; const z = normalF0[t * 4 + 2];
    const r = 1 / Math.sqrt(x * x + y * y + z * z);
    if (Number.isFinite(r) && r > 0) { n[t * 3] = x * r; n[t * 3 + 1] = y * r; n[t * 3 + 2] = z * r; }
  }
  // Rows: the weighted sums of normals and of weights.
  const across = new Float64Array(texels * 4);
  for (let row = 0; row < height; row++) {
    for (let col = 0; col < width; col++) {
      let sx = 0; let sy = 0; let sz = 0; let sw = 0;
      for (let k = -reach; k <= reach; k++) {
        const c = col + k;
        if (c < 0 || c >= width) continue;
        const t = row * width + c;
        if (!valid[t]) continue;
        const w = weights[k + reach];
        sx += n[t * 3] * w; sy += n[t * 3 + 1] * w; sz += n[t * 3 + 2] * w; sw += w;
      }
      const a = (row * width + col) * 4;
      across[a] = sx; across[a + 1] = sy; across[a + 2] = sz; across[a + 3] = sw;
    }
  }
  const out = new Float32Array(texels * 4);
  for (let row = 0; row < height; row++) {
    for (let col = 0; col < width; col++) {
      const t = row * width + col;
      if (!valid[t]) continue;
      let sx = 0; let sy = 0; let sz = 0; let total = 0;
      for (let k = -reach; k <= reach; k++) {
        const r = row + k;
        if (r < 0 || r >= height) continue;
        const a = (r * width + col) * 4;
        const w = weights[k + reach];
        sx += across[a] * w; sy += across[a + 1] * w; sz += across[a + 2] * w; total += across[a + 3] * w;
      }
      let mx = 0; let my = 0; let mz = 0;
      if (total > 0) { mx = sx / total; my = sy / total; mz = sz / total; }
      const [ox, oy, oz] = [n[t * 3], n[t * 3 + 1], n[t * 3 + 2]];
      const ml = Math.sqrt(mx * mx + my * my + mz * mz);
      if (ml > 0) {
        const inv = 1 / ml;
        mx *= inv; my *= inv; mz *= inv;
      } else {
        mx = ox; my = oy; mz = oz;
      }
      const ex = ox + (ox - mx) * gain;
      const ey = oy + (oy - my) * gain;
      const ez = oz + (oz - mz) * gain;
      const r = 1 / Math.sqrt(ex * ex + ey * ey + ez * ez);
      if (Number.isFinite(r) && r > 0) {
        out[t * 4] = ex * r; out[t * 4 + 1] = ey * r; out[t * 4 + 2] = ez * r;
      }
    }
  }
  return out;
}

export class Viewer {
  constructor(canvas, dot) {
    this.canvas = canvas;
    this.dot = dot;
    this.exposure = 1;
    this.mode = { name: 'plain', params: {} };
    this.sharp = null;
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
    this.sharpFor = null;
    // The surface's own axes: across the canvas to the right, and up it.
    const n = normalize(header.surface_normal);
    const right = normalize(cross([0, 1, 0], n));
    this.axes = { n, right, up: cross(n, right) };
    this.model = { textures };
    if (this.mode.name === 'unsharp') this.sharpen();
    this.setAngles(0, 0);
  }

  // Render in mode `name` (header.modes lists them) with `params` (its parameters by
  // their API names; raking's azimuth is the drag's).
  setMode(name, params = {}) {
    this.mode = { name, params: { ...params } };
    if (name === 'unsharp') this.sharpen();
    // The light the operator last put, so leaving the raking mode gives its zenith back.
    this.setAngles(this.asked.azimuthDeg, this.asked.zenithDeg);
  }

  // The unsharp-masked normals as a texture, remade when the radius or gain changes.
  sharpen() {
    const { radius, gain } = this.mode.params;
    const key = `${radius} ${gain}`;
    if (this.sharpFor === key) return;
    const gl = this.gl;
    const h = this.header;
    const data = unsharpNormals(this.model.textures[0], this.model.textures[1], h.width, h.height, radius / h.step, gain);
    if (!this.sharp) this.sharp = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.sharp);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, h.width, h.height, 0, gl.RGBA, gl.FLOAT, data);
    this.sharpFor = key;
  }

  // Put the light at `zenithDeg` from the surface normal and `azimuthDeg` round it
  // (0: to the right, 90: up), at the stack's lights' distance from the centre.
  // In the raking mode the zenith is the preset's: 90 deg less the elevation.
  setAngles(azimuthDeg, zenithDeg) {
    this.asked = { azimuthDeg, zenithDeg };
    if (this.mode.name === 'raking') zenithDeg = 90 - this.mode.params.elevation;
    const { n, right, up } = this.axes;
    const az = (azimuthDeg * Math.PI) / 180;
    const zen = (zenithDeg * Math.PI) / 180;
    const dir = add(add(scale(right, Math.sin(zen) * Math.cos(az)), scale(up, Math.sin(zen) * Math.sin(az))), scale(n, Math.cos(zen)));
    this.angles = { azimuthDeg, zenithDeg };
    this.light = add(this.header.centre, scale(dir, this.header.light_distance));
    const r = Math.min(1, zenithDeg / MAX_ZENITH_DEG);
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
    gl.uniform1i(gl.getUniformLocation(this.program, 'uModel'), ['paper', 'microfacet', 'ward'].indexOf(h.model));
    const { name, params } = this.mode;
    const modeIndex = ['plain', 'specular', 'diffuse-gain', 'unsharp', 'raking'].indexOf(name);
    gl.activeTexture(gl.TEXTURE3);
    gl.bindTexture(gl.TEXTURE_2D, name === 'unsharp' ? this.sharp : this.textures[1]);
    gl.uniform1i(gl.getUniformLocation(this.program, 'uSharp'), 3);
    gl.uniform1i(gl.getUniformLocation(this.program, 'uMode'), modeIndex);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uKd'), params.kd ?? 0);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uKs'), params.ks ?? 0);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uExponent'), params.exponent ?? 1);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uGain'), params.gain ?? 1);
    gl.uniform1f(gl.getUniformLocation(this.program, 'uExposureGain'), name === 'raking' ? this.rakingExposure() : 1);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
  }

  // The raking exposure (enhance::raking_exposure): 1 / cos of the light's incidence on
  // the surface plane at the centre.
  rakingExposure() {
    const toLight = sub(this.light, this.header.centre);
    const cos = dot(this.axes.n, scale(toLight, 1 / Math.hypot(...toLight)));
    return 1 / Math.max(cos, MIN_INCIDENCE_COS);
  }

  // The light now, the white it is shown against, and the mode with its parameters as
  // `/relight` takes them (raking's azimuth is the light's).
  state() {
    const { width, height } = this.header;
    const params = { ...this.mode.params };
    if (this.mode.name === 'raking') params.azimuth = this.angles.azimuthDeg;
    return { light: this.light, ...this.angles, white: this.white(), width, height, mode: this.mode.name, params };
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
