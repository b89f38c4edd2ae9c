// The player of isotrack's browser page (isotrack.viz.html inlines it after three.js and
// the data). Reads the JSON of `page_data`; the URL's #frame=K&trails=0 sets the view.
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
function bytes(s) { const b = atob(s), a = new Uint8Array(b.length);
  for (let i = 0; i < b.length; i++) a[i] = b.charCodeAt(i); return a; }
function f32(s) { return new Float32Array(bytes(s).buffer); }
function u32(s) { return new Uint32Array(bytes(s).buffer); }
const T = D.T, P = D.P, POS = f32(D.positions), ALIVE = bytes(D.alive), COL = bytes(D.colours);
const TR = u32(D.trails), NT = D.n_trails;
const lo = new THREE.Vector3(...D.lower), hi = new THREE.Vector3(...D.upper);
const centre = lo.clone().add(hi).multiplyScalar(0.5);
const diag = Math.max(hi.clone().sub(lo).length(), 1e-9);
const msg = document.getElementById("msg");
let renderer;
try { renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true }); }
catch (e) { msg.textContent = "This page needs WebGL, which this browser does not offer."; throw e; }
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(window.innerWidth, window.innerHeight);
document.getElementById("view").appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xffffff);
const camera = new THREE.PerspectiveCamera(35, window.innerWidth / window.innerHeight,
                                           diag * 1e-3, diag * 100);
// 3D: seen from the front right and above, the axis D.up upwards; 2D: from above
const VIEW = { x: [[1, 0, 0], [0.9, 1.1, -1.5]], y: [[0, 1, 0], [1.6, 0.6, -0.8]],
               z: [[0, 0, 1], [1.1, -1.5, 0.9]] }[D.up];
if (D.dim === 3) { camera.up.set(...VIEW[0]);
  camera.position.copy(centre).add(new THREE.Vector3(...VIEW[1]).multiplyScalar(0.75 * diag)); }
else camera.position.copy(centre).add(new THREE.Vector3(0, 0, 2.2 * diag));
const controls = new THREE.OrbitControls(camera, renderer.domElement);
controls.target.copy(centre); controls.update();
scene.add(new THREE.HemisphereLight(0xffffff, 0x888888, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.copy(camera.position); scene.add(sun);
controls.addEventListener("change", () => { sun.position.copy(camera.position); draw(); });

// ---- the surface: the moving mesh, or the particles on the level sets
let updateFrame;
const legend = [];
if (D.mesh) {
  const M = D.mesh, SRC = u32(M.source), N = M.n_vertices;
  const g = new THREE.BufferGeometry();
  const xyz = new Float32Array(3 * N);
  g.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
  g.setIndex(new THREE.BufferAttribute(u32(M.faces), 1));
  let mat;
  if (M.textured) {
    g.setAttribute("uv", new THREE.BufferAttribute(f32(M.uv), 2));
    const img = new Image();
    const tex = new THREE.Texture(img);
    tex.colorSpace = THREE.SRGBColorSpace; tex.flipY = true;
    img.onload = () => { tex.needsUpdate = true; draw(); };
    img.src = M.texture;
    mat = new THREE.MeshStandardMaterial({ map: tex, roughness: 0.9, side: THREE.DoubleSide });
    legend.push("<span class='sw' style='background:linear-gradient(90deg,#000,#fff)'></span>" +
                "the mesh with its texture, at the tracked vertices");
    if (D.lost) legend.push("lost vertices keep their last position");
  } else {
    const c = new Float32Array(3 * N);
    for (let j = 0; j < N; j++) for (let a = 0; a < 3; a++) c[3*j+a] = COL[3*SRC[j]+a] / 255;
    g.setAttribute("color", new THREE.BufferAttribute(c, 3));
    mat = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.8,
                                           side: THREE.DoubleSide });
    legend.push("<span class='sw' style='background:linear-gradient(90deg,#30123b,#28bceb," +
                "#a4fc3c,#fb7e21,#7a0403)'></span>the mesh, coloured by its vertices' initial x");
    if (D.lost) legend.push("lost vertices keep their last position");
  }
  scene.add(new THREE.Mesh(g, mat));
  updateFrame = (k) => {
    const o = 3 * P * k;
    for (let j = 0; j < N; j++) { const s = o + 3 * SRC[j];
      xyz[3*j] = POS[s]; xyz[3*j+1] = POS[s+1]; xyz[3*j+2] = POS[s+2]; }
    g.attributes.position.needsUpdate = true;
    g.computeVertexNormals(); g.computeBoundingSphere();
  };
} else {
  const g = new THREE.BufferGeometry(), xyz = new Float32Array(3 * P), c = new Float32Array(3 * P);
  g.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
  g.setAttribute("color", new THREE.BufferAttribute(c, 3));
  const dot = document.createElement("canvas"); dot.width = dot.height = 64;
  const cx = dot.getContext("2d"); cx.beginPath(); cx.arc(32, 32, 28, 0, 2 * Math.PI);
  cx.fillStyle = "#fff"; cx.fill(); cx.lineWidth = 4; cx.strokeStyle = "#000"; cx.stroke();
  const sprite = new THREE.Texture(dot); sprite.needsUpdate = true;
  const pts = new THREE.Points(g, new THREE.PointsMaterial({ size: 0.018 * diag, map: sprite,
    vertexColors: true, alphaTest: 0.5, sizeAttenuation: true }));
  if (P > 3000) pts.material.size = 0.012 * diag;
  pts.renderOrder = 4; if (D.dim === 2) pts.material.depthTest = false; scene.add(pts);
  legend.push("<span class='sw' style='background:linear-gradient(90deg,#30123b,#28bceb," +
              "#a4fc3c,#fb7e21,#7a0403)'></span>particles, coloured by initial x");
  if (D.lost) legend.push("<span class='sw' style='background:#808080'></span>lost particles");
  let lsObj = null, setLevel = () => {};
  const L = D.level_sets;
  if (L && L.kind === "lines") {
    const S = f32(L.segments), start = [0];
    for (const n of L.counts) start.push(start[start.length - 1] + n);
    const lg = new THREE.BufferGeometry(), buf = new Float32Array(6 * Math.max(...L.counts, 1));
    lg.setAttribute("position", new THREE.BufferAttribute(buf, 3));
    lsObj = new THREE.LineSegments(lg, new THREE.LineBasicMaterial({ color: 0x000000 }));
    setLevel = (k) => { const n = L.counts[k]; buf.fill(0);
      for (let i = 0; i < 2 * n; i++) { const s = 2 * (2 * start[k] + i);
        buf[3*i] = S[s]; buf[3*i+1] = S[s+1]; buf[3*i+2] = 0; }
      lg.setDrawRange(0, 2 * n); lg.attributes.position.needsUpdate = true; };
    legend.push("<span class='sw' style='background:#000;height:2px'></span>the zero level set");
  } else if (L && L.kind === "surface") {
    const V = f32(L.vertices), F = u32(L.faces), vs = [0], fs = [0];
    for (let k = 0; k < T; k++) { vs.push(vs[k] + L.n_vertices[k]); fs.push(fs[k] + L.n_faces[k]); }
    const meshes = [];
    const smat = new THREE.MeshStandardMaterial({ color: 0xbbbbbb, roughness: 0.7,
      transparent: true, opacity: 0.55, side: THREE.DoubleSide, depthWrite: false });
    setLevel = (k) => {
      if (!meshes[k]) { const sg = new THREE.BufferGeometry();
        sg.setAttribute("position", new THREE.BufferAttribute(V.slice(3*vs[k], 3*vs[k+1]), 3));
        sg.setIndex(new THREE.BufferAttribute(F.slice(3*fs[k], 3*fs[k+1]), 1));
        sg.computeVertexNormals(); meshes[k] = new THREE.Mesh(sg, smat); }
      if (lsObj) scene.remove(lsObj); lsObj = meshes[k]; scene.add(lsObj); };
    legend.push("<span class='sw' style='background:#bbb'></span>the zero level set");
  }
  if (lsObj) scene.add(lsObj);
  updateFrame = (k) => {
    const o = 3 * P * k;
    for (let j = 0; j < 3 * P; j++) xyz[j] = POS[o + j];
    for (let j = 0; j < P; j++) { const live = ALIVE[P * k + j];
      for (let a = 0; a < 3; a++) c[3*j+a] = live ? COL[3*j+a] / 255 : 0.5; }
    g.attributes.position.needsUpdate = true; g.attributes.color.needsUpdate = true;
    g.computeBoundingSphere(); setLevel(k);
  };
}

// ---- trails: segment (frame f -> f+1) of trail i is at 2 (f NT + i); drawn in front
let trails = null;
if (NT > 0 && T > 1) {
  const n = NT * (T - 1), xyz = new Float32Array(6 * n), c = new Float32Array(6 * n);
  for (let f = 0; f < T - 1; f++) for (let i = 0; i < NT; i++) {
    const p = TR[i], s = 6 * (f * NT + i);
    for (let a = 0; a < 3; a++) {
      xyz[s+a] = POS[3*(P*f+p)+a]; xyz[s+3+a] = POS[3*(P*(f+1)+p)+a];
      c[s+a] = c[s+3+a] = 0.75 * COL[3*p+a] / 255; }
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
  g.setAttribute("color", new THREE.BufferAttribute(c, 3));
  trails = new THREE.LineSegments(g, new THREE.LineBasicMaterial({ vertexColors: true,
    depthTest: false, transparent: true, opacity: 0.9 }));
  trails.renderOrder = 3; scene.add(trails);
  legend.push("<span class='sw' style='height:3px;background:linear-gradient(90deg,#30123b," +
              "#28bceb,#a4fc3c,#fb7e21,#7a0403)'></span>trails: the paths " +
              "so far of " + NT + " of the " + P + " points (drawn in front)");
}
document.getElementById("legend").innerHTML = legend.join("<br>");

// ---- time: slider, play/pause, the URL's #frame=K
const slider = document.getElementById("slider"), label = document.getElementById("label");
const play = document.getElementById("play"), trailBox = document.getElementById("trails");
slider.max = String(T - 1);
let frame = 0, playing = false, last = 0;
function setFrame(k) {
  frame = ((k % T) + T) % T; slider.value = String(frame); updateFrame(frame);
  if (trails) { trails.visible = trailBox.checked; trails.geometry.setDrawRange(0, 2 * NT * frame); }
  let lost = 0; for (let j = 0; j < P; j++) lost += ALIVE[P * frame + j] ? 0 : 1;
  label.textContent = "t = " + D.times[frame].toPrecision(3) + "  (frame " + frame + " of 0-" +
                      (T - 1) + ")" + (lost ? ", " + lost + " lost" : "");
  document.title = D.title + " - frame " + frame;
  draw();
}
function draw() { renderer.render(scene, camera); }
function tick(now) {
  if (!playing) return;
  if (now - last >= 1000 / D.fps) { last = now; setFrame(frame + 1); }
  requestAnimationFrame(tick);
}
function setPlaying(on) { playing = on; play.textContent = on ? "Pause" : "Play";
  if (on) requestAnimationFrame(tick); }
play.addEventListener("click", () => setPlaying(!playing));
slider.addEventListener("input", () => { setPlaying(false); setFrame(Number(slider.value)); });
trailBox.addEventListener("change", () => setFrame(frame));
window.addEventListener("resize", () => { camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix(); renderer.setSize(window.innerWidth, window.innerHeight); draw(); });
const q = new URLSearchParams(location.hash.slice(1));
if (q.get("trails") === "0") trailBox.checked = false;
if (q.has("frame")) setFrame(Number(q.get("frame")) || 0);
else { setFrame(0); setPlaying(true); }
