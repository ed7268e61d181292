// The facefactor viewer page: controls on the left, the meshes of a view side by side on the right.
// Every number shown comes from the server's JSON API (facefactor.viz.viewer.server); this script
// only draws (three.js, one renderer, one viewport per mesh, one shared orbit camera) and sends
// what the user asks for.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const $ = (id) => document.getElementById(id);
const SKIN = [0.80, 0.74, 0.68];
const TITLES = { input: "input", reconstruction: "reconstruction", edited: "edited",
                 identity: "identity", expression: "expression", scan: "scan", fitted: "fitted" };
const SCAN_GREY = [0.45, 0.47, 0.52];

// The page's state; `window.facefactorViewer` lets a test see what was drawn.
const state = {
  info: null, run: null, face: null, faceName: "", expr: null, exprName: "",
  intensity: 1, edits: {}, heatmap: false, result: null, computed: 0, busy: false, pending: false,
  ready: false, topology: {}, fitting: null,
};
window.facefactorViewer = state;

function showMessage(text, kind = "error") {
  const m = $("message");
  m.textContent = text || "";
  m.className = text ? kind : "";
}

// The session token the server put in the page; every POST carries it (the server refuses one without).
const TOKEN = document.querySelector('meta[name="facefactor-token"]').content;

async function api(path, options = {}) {
  let response;
  if (options.method === "POST") {
    options = { ...options, headers: { ...(options.headers || {}), "X-Facefactor-Token": TOKEN } };
  }
  try {
    response = await fetch(path, options);
  } catch (err) {
    throw new Error(`the viewer server did not answer (${err.message})`);
  }
  const type = response.headers.get("Content-Type") || "";
  const body = type.includes("application/json") ? await response.json() : await response.blob();
  if (!response.ok) {
    throw new Error(body && body.error ? body.error : `HTTP ${response.status}`);
  }
  return body;
}

function decode(a) {
  const bin = atob(a.b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  if (a.dtype === "f4") return new Float32Array(bytes.buffer);
  if (a.dtype === "u4") return new Uint32Array(bytes.buffer);
  return bytes;
}

// ---------------------------------------------------------------------------------------------
// Drawing

const canvas = $("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setScissorTest(true);
const camera = new THREE.PerspectiveCamera(25, 1, 0.1, 1e5);
const controls = new OrbitControls(camera, canvas);
controls.addEventListener("change", () => draw());
let panels = [];  // {name, scene, mesh}

function makeScene() {
  // A hemisphere light and a head light that follows the camera (set in draw()).
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4f4f4);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x666666, 1.2));
  const light = new THREE.DirectionalLight(0xffffff, 1.8);
  scene.add(light, light.target);
  scene.userData.light = light;
  return scene;
}

function setPanels(names, faces) {
  for (const p of panels) p.mesh.geometry.dispose();
  panels = names.map((name) => {
    const scene = makeScene();
    const geometry = new THREE.BufferGeometry();
    let mesh;
    if (name === "scan") {  // a raw scan's points (in the model's frame), coloured by their residual
      mesh = new THREE.Points(geometry, new THREE.PointsMaterial({ vertexColors: true, size: 1.2 }));
      scene.add(mesh);
      return { name, scene, mesh };
    }
    geometry.setIndex(new THREE.BufferAttribute(faces, 1));
    const material = new THREE.MeshPhongMaterial({ vertexColors: true, side: THREE.DoubleSide, shininess: 18 });
    mesh = new THREE.Mesh(geometry, material);
    scene.add(mesh);
    return { name, scene, mesh };
  });
  $("labels").replaceChildren(...names.map((n) => {
    const d = document.createElement("div");
    d.id = `label-${n}`;
    d.textContent = TITLES[n] || n;
    d.appendChild(document.createElement("small"));
    return d;
  }));
  resize();
}

function resize() {
  const width = canvas.parentElement.clientWidth;
  const n = Math.max(panels.length, 1);
  // Fill the window below the labels (and above the colour bar), whatever the number of panels.
  const above = $("labels").offsetHeight, below = 34;  // the colour bar's row, shown or not
  const height = Math.max(200, window.innerHeight - above - below - 4);
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height, true);
  draw();
}
window.addEventListener("resize", resize);

function draw() {
  const width = canvas.clientWidth, height = canvas.clientHeight, n = panels.length;
  if (!n) return;
  const w = width / n;
  camera.aspect = w / height;
  camera.updateProjectionMatrix();
  const up = camera.up.clone().multiplyScalar(0.4 * camera.position.distanceTo(controls.target));
  panels.forEach((p, i) => {
    const light = p.scene.userData.light;
    light.position.copy(camera.position).add(up);
    light.target.position.copy(controls.target);
    renderer.setViewport(i * w, 0, w, height);
    renderer.setScissor(i * w, 0, w, height);
    renderer.render(p.scene, camera);
  });
}

function fitCamera(verts) {
  // Frame the input's bounding box in one panel, looking along -z (faces look towards +z).
  const box = new THREE.Box3().setFromArray(verts);
  const center = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3());
  const aspect = canvas.clientWidth / Math.max(panels.length, 1) / Math.max(canvas.clientHeight, 1);
  const t = Math.tan((camera.fov / 2) * Math.PI / 180);
  const dist = 1.12 * Math.max(size.y / 2 / t, size.x / 2 / (t * aspect)) + size.z / 2;
  const radius = size.length() / 2 || 1;
  controls.target.copy(center);
  camera.near = radius / 100;
  camera.far = radius * 100;
  camera.position.set(center.x, center.y, center.z + (dist || radius));
  camera.up.set(0, 1, 0);
  controls.update();
}

function skinColors(nv) {
  const c = new Float32Array(3 * nv);
  for (let i = 0; i < nv; i++) c.set(SKIN, 3 * i);
  return c;
}

function showResult(result, refit) {
  const names = (result.scan ? ["scan"] : []).concat(Object.keys(result.meshes));
  const run = state.info.runs[state.run];
  const faces = state.topology[state.run];
  if (panels.length !== names.length || panels.some((p, i) => p.name !== names[i]) || refit) {
    setPanels(names, faces);
  }
  for (const p of panels) {
    const verts = decode(p.name === "scan" ? result.scan : result.meshes[p.name]);
    const g = p.mesh.geometry;
    g.setAttribute("position", new THREE.BufferAttribute(verts, 3));
    let colors = p.name === "scan" ? skinColors(verts.length / 3).map((v, i) => SCAN_GREY[i % 3])
                                   : skinColors(verts.length / 3);
    if (state.heatmap && result.colors[p.name]) {
      const c = decode(result.colors[p.name]);
      colors = Float32Array.from(c, (v) => v / 255);
    }
    g.setAttribute("color", new THREE.BufferAttribute(colors, 3));
    if (p.name !== "scan") g.computeVertexNormals();
    g.computeBoundingSphere();
  }
  if (refit) fitCamera(decode(result.meshes.input || result.meshes.fitted));
  const s = result.summary;
  const small = (n, text) => { const el = $(`label-${n}`); if (el) el.querySelector("small").textContent = text; };
  small("input", result.face);
  if (result.scan) {
    const f = s.fit;
    small("scan", `${result.face}: ${f.points} points` + (state.heatmap ? `; residual colours 0-${+Number(s.vmax_reconstruction).toPrecision(3)} mm` : ""));
    small("fitted", `mean residual ${f.mean_residual_mm.toFixed(3)} mm (median ${f.median_residual_mm.toFixed(3)}), ` +
                    `${f.iterations} iterations, ${f.seconds.toFixed(1)} s`);
  }
  const mm = (v) => `${+Number(v).toPrecision(3)}`;
  const scale = (top) => (state.heatmap ? `; colours 0-${mm(top)} mm` : "");
  small("reconstruction", `E_avd ${s.e_avd.toFixed(3)} mm, max ${s.e_max.toFixed(3)}${scale(s.vmax_reconstruction)}`);
  small("edited", `from ${result.scan ? "fitted" : "input"}: mean ${s.change_mean.toFixed(3)} mm, max ${s.change_max.toFixed(3)}${scale(s.vmax_edited)}`);
  if (result.expression) small("expression", `of ${result.expression}`);
  $("colorbar").hidden = !state.heatmap;
  $("cb-max").textContent = `top: reconstruction ${mm(s.vmax_reconstruction)} mm, edited ${mm(s.vmax_edited)} mm`;
  $("status").textContent = `${run.method}: ${result.face}` + (result.expression ? `, expression of ${result.expression}` : "");
  draw();
}

// ---------------------------------------------------------------------------------------------
// Requests

function viewRequest() {
  const edits = {};
  for (const [f, amounts] of Object.entries(state.edits)) if (amounts.some((a) => a !== 0)) edits[f] = amounts;
  return { run: state.run, face: state.face, expression: state.expr, intensity: state.intensity, edits };
}

async function compute(refit = false) {
  if (state.face === null) return;
  if (state.busy) { state.pending = true; state.pendingRefit ||= refit; return true; }
  state.busy = true;
  let ok = false;
  try {
    const result = await api("/api/compute", { method: "POST", headers: { "Content-Type": "application/json" },
                                                body: JSON.stringify(viewRequest()) });
    state.result = result;
    showResult(result, refit);
    state.computed += 1;
    ok = true;
  } catch (err) {
    showMessage(err.message);
  } finally {
    state.busy = false;
  }
  if (state.pending) {
    const again = state.pendingRefit;
    state.pending = false; state.pendingRefit = false;
    await compute(again);
  }
  return ok;
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// Wait for the server's fit of an uploaded scan, showing its progress; the final status.
async function waitForFit(r) {
  state.fitting = r.token;
  try {
    for (;;) {
      const f = await api(`/api/fit?token=${encodeURIComponent(r.token)}`);
      if (f.state === "done" || f.state === "failed") return f;
      showMessage(`${r.name}: ${r.points} points; fitting the model (${f.state}` +
                  (f.iterations ? `, iteration ${f.iteration} of ${f.iterations}` : "") +
                  `, ${(f.waited_s + f.elapsed_s).toFixed(1)} s)`, "info");
      await sleep(300);
    }
  } finally {
    state.fitting = null;
  }
}

async function upload(file, onto, scan = false) {
  if (!file) return;
  if (file.size > state.info.max_upload_bytes) {
    showMessage(`${file.name}: ${file.size} bytes, over the upload cap of ${state.info.max_upload_bytes} bytes`);
    return;
  }
  try {
    const r = await api(`/api/upload?run=${state.run}&name=${encodeURIComponent(file.name)}&scan=${scan ? 1 : 0}`,
                        { method: "POST", body: file, headers: { "Content-Type": "application/octet-stream" } });
    let note = `${r.name}: ${r.vertices} vertices, read`;
    if (r.kind === "scan") {
      const f = await waitForFit(r);
      if (f.state === "failed") { showMessage(f.error); return; }
      const s = f.summary;
      note = `${r.name}: ${r.points} points, fitted: mean residual ${s.mean_residual_mm.toFixed(3)} mm ` +
             `(${s.iterations} iterations, ${s.seconds.toFixed(1)} s)`;
    }
    if (onto === "face") { state.face = { upload: r.token }; state.faceName = r.name; }
    else { state.expr = { upload: r.token }; state.exprName = r.name; }
    showMessage(note, "info");
    updateFaceNames();
    await compute(onto === "face");
  } catch (err) {
    showMessage(err.message);
  }
}

async function download() {
  try {
    const blob = await api("/api/download", { method: "POST", headers: { "Content-Type": "application/json" },
                                              body: JSON.stringify(viewRequest()) });
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = `facefactor_${state.info.runs[state.run].name}_edited.obj`.replace(/[^A-Za-z0-9_.-]+/g, "_");
    document.body.appendChild(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  } catch (err) {
    showMessage(err.message);
  }
}

// ---------------------------------------------------------------------------------------------
// Controls

function fillStores(select, ids) {
  select.replaceChildren(...ids.map((id) => {
    const s = state.info.stores[id];
    const o = document.createElement("option");
    o.value = id; o.textContent = `${s.name} (${s.samples})`;
    return o;
  }));
}

function updateFaceNames() {
  $("face-name").textContent = state.face ? (state.face.upload ? state.faceName : "") : "no face loaded";
  $("expr-name").textContent = state.expr ? (state.expr.upload ? state.exprName : `store face`) : "none";
}

function buildSliders(run) {
  const box = $("sliders");
  box.replaceChildren();
  state.edits = {};
  const range = state.info.slider_range;
  for (const f of run.factors) {
    const fs = document.createElement("fieldset");
    const legend = document.createElement("legend");
    legend.textContent = `${f.name} code`;
    fs.appendChild(legend);
    if (!f.directions) {
      const p = document.createElement("div");
      p.className = "note";
      p.textContent = `no principal directions: ${f.why}`;
      fs.appendChild(p);
    }
    state.edits[f.name] = new Array(f.directions).fill(0);
    for (let k = 1; k <= f.directions; k++) {
      const row = document.createElement("div");
      row.className = "slider";
      const label = document.createElement("label");
      label.textContent = `pc${k}`;
      const input = document.createElement("input");
      Object.assign(input, { type: "range", min: -range, max: range, step: 0.1, value: 0,
                             id: `slider-${f.name}-${k}` });
      input.title = `${f.name} pc${k}: standard deviations (std ${f.std[k - 1].toPrecision(3)})`;
      label.htmlFor = input.id;
      const out = document.createElement("output");
      out.textContent = "0.0";
      input.addEventListener("input", () => {
        state.edits[f.name][k - 1] = Number(input.value);
        out.textContent = Number(input.value).toFixed(1);
        compute();
      });
      row.append(label, input, out);
      fs.appendChild(row);
    }
    box.appendChild(fs);
  }
}

async function selectRun(id) {
  state.run = id;
  const run = state.info.runs[id];
  $("run-info").textContent = `${run.method}; codes: ${run.factors.map((f) => f.name).join(", ")}; ` +
    `${run.num_vertices} vertices`;
  fillStores($("store"), run.stores);
  fillStores($("expr-store"), run.stores);
  for (const id2 of ["store", "index", "load", "expr-store", "expr-index", "load-expr"]) {
    $(id2).disabled = run.stores.length === 0;
  }
  $("transfer-box").hidden = !run.transfer;
  $("intensity-box").hidden = !run.intensity;
  state.expr = null; state.intensity = 1; $("intensity").value = 1; $("intensity-value").textContent = "1.00";
  buildSliders(run);
  if (!state.topology[id]) {
    const t = await api(`/api/topology?run=${id}`);
    state.topology[id] = decode(t.faces);
  }
  state.face = run.stores.length ? { store: run.stores[0], index: 0 } : null;
  updateFaceNames();
  if (!state.face) showMessage("no store in this model's topology: upload a face", "info");
  await compute(true);
}

function wire() {
  $("run").addEventListener("change", () => selectRun(Number($("run").value)).catch((e) => showMessage(e.message)));
  $("load").addEventListener("click", async () => {
    // A face by index (12, -1) or by name (id0003/smile); a failed load keeps the previous face.
    const text = $("index").value.trim();
    const previous = state.face;
    state.face = { store: Number($("store").value), index: text.includes("/") ? text : Math.trunc(Number(text)) };
    showMessage("");
    if (!(await compute(true))) { state.face = previous; }
    updateFaceNames();
  });
  $("upload").addEventListener("change", async (ev) => { await upload(ev.target.files[0], "face"); ev.target.value = ""; });
  $("upload-scan").addEventListener("change", async (ev) => { await upload(ev.target.files[0], "face", true); ev.target.value = ""; });
  $("upload-expr-scan").addEventListener("change", async (ev) => { await upload(ev.target.files[0], "expr", true); ev.target.value = ""; });
  $("load-expr").addEventListener("click", () => {
    const text = $("expr-index").value.trim();
    state.expr = { store: Number($("expr-store").value), index: text.includes("/") ? text : Math.trunc(Number(text)) };
    updateFaceNames();
    $("expr-name").textContent = `${$("expr-store").selectedOptions[0].textContent.split(" (")[0]}#${state.expr.index}`;
    compute();
  });
  $("upload-expr").addEventListener("change", async (ev) => { await upload(ev.target.files[0], "expr"); ev.target.value = ""; });
  $("clear-expr").addEventListener("click", () => { state.expr = null; updateFaceNames(); compute(); });
  $("intensity").addEventListener("input", () => {
    state.intensity = Number($("intensity").value);
    $("intensity-value").textContent = state.intensity.toFixed(2);
    compute();
  });
  $("heatmap").addEventListener("change", () => {
    state.heatmap = $("heatmap").checked;
    if (state.result) showResult(state.result, false);
  });
  $("reset").addEventListener("click", () => {
    for (const input of $("sliders").querySelectorAll("input[type=range]")) {
      input.value = 0;
      input.nextElementSibling.textContent = "0.0";
    }
    for (const f of Object.keys(state.edits)) state.edits[f].fill(0);
    state.intensity = 1; $("intensity").value = 1; $("intensity-value").textContent = "1.00";
    compute();
  });
  $("download").addEventListener("click", download);
}

async function start() {
  try {
    state.info = await api("/api/info");
    const bar = state.info.colorbar.map((c, i, all) => `rgb(${c[0]},${c[1]},${c[2]}) ${(100 * i / (all.length - 1)).toFixed(0)}%`);
    $("cb-bar").style.background = `linear-gradient(to right, ${bar.join(", ")})`;
    $("run").replaceChildren(...state.info.runs.map((r) => {
      const o = document.createElement("option");
      o.value = r.id; o.textContent = `${r.name} (${r.method})`;
      return o;
    }));
    wire();
    await selectRun(0);
    if (!state.info.ready) waitForDirections();
  } catch (err) {
    showMessage(err.message);
  }
  state.ready = true;
}

// The server computes the sliders' principal directions after it opens its port: show how far
// it is, and build the sliders when they are there.
async function waitForDirections() {
  const info = await api("/api/info");
  const l = info.loading;
  $("status").textContent = info.ready ? "" :
    `computing principal directions for the sliders: ${l.done}/${l.total} codes done${l.text ? ` (now ${l.text})` : ""}`;
  if (!info.ready) { setTimeout(() => waitForDirections().catch((e) => showMessage(e.message)), 1000); return; }
  state.info.runs = info.runs;
  state.info.ready = true;
  if (state.run !== null) buildSliders(state.info.runs[state.run]);
}

start();
