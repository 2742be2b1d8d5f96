// mrgpd's bundled glTF viewer (written for mrgpd, no library): reads the binary glTF (GLB) that
// mrgpd.vis3d embedded as base64 in <script id="mrgpd-glb">, and draws its points, lines and
// triangles with WebGL. Drag to orbit, wheel to zoom, shift-drag (or right-drag) to pan.
// Handles what trimesh's exporter writes: node matrices / TRS, POSITION, COLOR_0, indices,
// baseColorFactor, modes 0 (points), 1 (lines), 4 (triangles). Needs no network.
// Up is glTF's +y (mrgpd's glb turns its z-up world frame so in a root node, like any glTF).
(function () {
  "use strict";
  const canvas = document.getElementById("mrgpd-canvas");
  const gl = canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true });
  if (!gl) { document.getElementById("mrgpd-legend").textContent += " (WebGL unavailable)"; return; }

  // ---- GLB ----------------------------------------------------------------------------------
  const b64 = document.getElementById("mrgpd-glb").textContent.replace(/\s+/g, "");
  const raw = atob(b64);
  const bin = new Uint8Array(raw.length);
  for (let i = 0; i < raw.length; i++) bin[i] = raw.charCodeAt(i);
  const dv = new DataView(bin.buffer);
  let json = null, body = null;
  for (let off = 12; off + 8 <= bin.length;) {
    const len = dv.getUint32(off, true), type = dv.getUint32(off + 4, true);
    const chunk = bin.subarray(off + 8, off + 8 + len);
    if (type === 0x4E4F534A) json = JSON.parse(new TextDecoder().decode(chunk));
    else if (type === 0x004E4942) body = chunk;
    off += 8 + len;
  }
  const TYPES = { 5126: Float32Array, 5125: Uint32Array, 5123: Uint16Array, 5121: Uint8Array };
  const SIZES = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4, MAT4: 16 };
  function accessor(i) {
    const a = json.accessors[i], v = json.bufferViews[a.bufferView], T = TYPES[a.componentType];
    const n = SIZES[a.type], start = body.byteOffset + (v.byteOffset || 0) + (a.byteOffset || 0);
    const arr = new T(body.buffer.slice(start, start + a.count * n * T.BYTES_PER_ELEMENT));
    if (!a.normalized) return { arr: arr, n: n, count: a.count };
    const scale = T === Uint8Array ? 255 : 65535, f = new Float32Array(arr.length);
    for (let k = 0; k < arr.length; k++) f[k] = arr[k] / scale;
    return { arr: f, n: n, count: a.count };
  }

  // ---- 4x4 matrices, column-major as glTF and WebGL ------------------------------------------
  function mul(a, b) {
    const o = new Float32Array(16);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }
  const I = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]);
  function trs(node) {
    if (node.matrix) return new Float32Array(node.matrix);
    const t = node.translation || [0, 0, 0], q = node.rotation || [0, 0, 0, 1], s = node.scale || [1, 1, 1];
    const [x, y, z, w] = q;
    return new Float32Array([
      (1 - 2 * (y * y + z * z)) * s[0], 2 * (x * y + z * w) * s[0], 2 * (x * z - y * w) * s[0], 0,
      2 * (x * y - z * w) * s[1], (1 - 2 * (x * x + z * z)) * s[1], 2 * (y * z + x * w) * s[1], 0,
      2 * (x * z + y * w) * s[2], 2 * (y * z - x * w) * s[2], (1 - 2 * (x * x + y * y)) * s[2], 0,
      t[0], t[1], t[2], 1]);
  }

  // ---- primitives to flat world-space arrays ------------------------------------------------
  const batches = [];
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  function addPrimitive(p, M) {
    const pos = accessor(p.attributes.POSITION);
    const col = p.attributes.COLOR_0 !== undefined ? accessor(p.attributes.COLOR_0) : null;
    const mat = p.material !== undefined ? json.materials[p.material] : null;
    const base = (mat && mat.pbrMetallicRoughness && mat.pbrMetallicRoughness.baseColorFactor) || [0.7, 0.7, 0.7, 1];
    const idx = p.indices !== undefined ? accessor(p.indices).arr : null;
    const mode = p.mode === undefined ? 4 : p.mode;
    const count = idx ? idx.length : pos.count;
    const P = new Float32Array(count * 3), C = new Float32Array(count * 4), N = new Float32Array(count * 3);
    for (let k = 0; k < count; k++) {
      const v = idx ? idx[k] : k, x = pos.arr[v * 3], y = pos.arr[v * 3 + 1], z = pos.arr[v * 3 + 2];
      for (let r = 0; r < 3; r++) {
        const w = M[r] * x + M[4 + r] * y + M[8 + r] * z + M[12 + r];
        P[k * 3 + r] = w;
        lo[r] = Math.min(lo[r], w); hi[r] = Math.max(hi[r], w);
      }
      for (let c = 0; c < 4; c++) C[k * 4 + c] = col ? (c < col.n ? col.arr[v * col.n + c] : 1) * base[c] : base[c];
    }
    if (mode === 4) {  // flat normals per triangle
      for (let t = 0; t + 2 < count; t += 3) {
        const a = [0, 1, 2].map(r => P[(t + 1) * 3 + r] - P[t * 3 + r]);
        const b = [0, 1, 2].map(r => P[(t + 2) * 3 + r] - P[t * 3 + r]);
        const n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
        const l = Math.hypot(n[0], n[1], n[2]) || 1;
        for (let j = 0; j < 3; j++) for (let r = 0; r < 3; r++) N[(t + j) * 3 + r] = n[r] / l;
      }
    }
    const buf = (data) => { const b = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, b); gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW); return b; };
    batches.push({ mode: mode === 0 ? gl.POINTS : mode === 1 ? gl.LINES : gl.TRIANGLES, lit: mode === 4,
                   count: count, P: buf(P), C: buf(C), N: buf(N), alpha: base[3] < 1 });
  }
  function walk(i, parent) {
    const node = json.nodes[i], M = mul(parent, trs(node));
    if (node.mesh !== undefined) json.meshes[node.mesh].primitives.forEach(p => addPrimitive(p, M));
    (node.children || []).forEach(c => walk(c, M));
  }
  json.scenes[json.scene || 0].nodes.forEach(i => walk(i, I));

  // ---- shaders ------------------------------------------------------------------------------
  function shader(type, src) {
    const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s); return s;
  }
  const prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER,
    "attribute vec3 p; attribute vec4 c; attribute vec3 n; uniform mat4 mvp; uniform float lit, size;" +
    "varying vec4 vc; void main(){ gl_Position = mvp * vec4(p, 1.0); gl_PointSize = size;" +
    " float d = abs(dot(normalize(n + vec3(1e-6)), normalize(vec3(0.3, 0.5, 0.8))));" +
    " vc = vec4(c.rgb * mix(1.0, 0.35 + 0.65 * d, lit), c.a); }"));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
    "precision mediump float; varying vec4 vc; void main(){ gl_FragColor = vc; }"));
  gl.linkProgram(prog);
  gl.useProgram(prog);
  const loc = { p: gl.getAttribLocation(prog, "p"), c: gl.getAttribLocation(prog, "c"), n: gl.getAttribLocation(prog, "n"),
                mvp: gl.getUniformLocation(prog, "mvp"), lit: gl.getUniformLocation(prog, "lit"),
                size: gl.getUniformLocation(prog, "size") };

  // ---- camera: orbit about the scene's centre, +y up (glTF's up) -----------------------------
  // yaw turns about +y from +x towards -z (world +y in mrgpd's z-up frame), pitch lifts towards +y.
  const centre = [0, 1, 2].map(r => isFinite(lo[r]) ? (lo[r] + hi[r]) / 2 : 0);
  const extent = Math.max(1e-3, ...[0, 1, 2].map(r => isFinite(lo[r]) ? hi[r] - lo[r] : 1));
  const view = { yaw: -0.9, pitch: 0.75, dist: 1.6 * extent, target: centre.slice() };
  function eyeBasis() {
    const cp = Math.cos(view.pitch), e = [cp * Math.cos(view.yaw), Math.sin(view.pitch), -cp * Math.sin(view.yaw)];
    const eye = [0, 1, 2].map(r => view.target[r] + view.dist * e[r]);
    const f = [-e[0], -e[1], -e[2]];
    let s = [-f[2], 0, f[0]]; const sl = Math.hypot(s[0], s[2]) || 1; s = s.map(x => x / sl);  // f x up
    const u = [s[1] * f[2] - s[2] * f[1], s[2] * f[0] - s[0] * f[2], s[0] * f[1] - s[1] * f[0]];
    return { eye: eye, f: f, s: s, u: u };
  }
  function mvp() {
    const b = eyeBasis(), dot = (a, c) => a[0] * c[0] + a[1] * c[1] + a[2] * c[2];
    const V = new Float32Array([b.s[0], b.u[0], -b.f[0], 0, b.s[1], b.u[1], -b.f[1], 0, b.s[2], b.u[2], -b.f[2], 0,
                                -dot(b.s, b.eye), -dot(b.u, b.eye), dot(b.f, b.eye), 1]);
    const near = view.dist / 100, far = view.dist * 10 + extent * 4, t = 1 / Math.tan(0.4);
    const aspect = canvas.width / Math.max(1, canvas.height);
    const Pm = new Float32Array([t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) / (near - far), -1,
                                 0, 0, 2 * far * near / (near - far), 0]);
    return mul(Pm, V);
  }

  function draw() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.floor(canvas.clientWidth * dpr), h = Math.floor(canvas.clientHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(0.97, 0.97, 0.98, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST); gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
    gl.uniformMatrix4fv(loc.mvp, false, mvp());
    gl.uniform1f(loc.size, 3.0 * dpr);
    const order = batches.filter(b => !b.alpha).concat(batches.filter(b => b.alpha));  // see-through last
    for (const b of order) {
      gl.depthMask(!b.alpha);
      gl.uniform1f(loc.lit, b.lit ? 1 : 0);
      for (const [name, buf, n] of [["p", b.P, 3], ["c", b.C, 4], ["n", b.N, 3]]) {
        gl.bindBuffer(gl.ARRAY_BUFFER, buf); gl.enableVertexAttribArray(loc[name]);
        gl.vertexAttribPointer(loc[name], n, gl.FLOAT, false, 0, 0);
      }
      gl.drawArrays(b.mode, 0, b.count);
    }
    gl.depthMask(true);
  }

  let drag = null;
  canvas.addEventListener("contextmenu", e => e.preventDefault());
  canvas.addEventListener("mousedown", e => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", e => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const b = eyeBasis(), k = view.dist / canvas.clientHeight;
      for (let r = 0; r < 3; r++) view.target[r] += (-dx * b.s[r] + dy * b.u[r]) * k;
    } else {
      view.yaw -= dx * 0.01;
      view.pitch = Math.max(-1.55, Math.min(1.55, view.pitch + dy * 0.01));
    }
    draw();
  });
  canvas.addEventListener("wheel", e => { e.preventDefault(); view.dist *= Math.exp(e.deltaY * 0.001); draw(); },
                          { passive: false });
  window.addEventListener("resize", draw);
  draw();
})();
