// scantalk studio: upload a mesh + speech, inspect, follow the job, play the result in sync with the audio.
import * as THREE from "three";
import { OrbitControls, GLTFLoader, OBJLoader, PLYLoader } from "three";

const $ = (id) => document.getElementById(id);
const FORMATS = ["npz", "glb", "usd", "pc2", "mp4"];
const AXES = { "+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1] };

const state = { mesh: null, audio: null, job: null, phase: "idle", duration: 0, error: null, playing: false };
window.studio = { state };

// ------------------------------------------------------------------ viewer
class Viewer {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.renderer.setSize(canvas.clientWidth || 640, canvas.clientHeight || 640, false);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xc8ccd0);
    this.camera = new THREE.PerspectiveCamera(30, 1, 0.001, 1000);
    this.controls = new OrbitControls(this.camera, canvas);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x445566, 1.4));
    const key = new THREE.DirectionalLight(0xffffff, 1.6);
    key.position.set(0.6, 0.8, 1.0);
    this.camera.add(key);
    this.scene.add(this.camera);
    this.object = null;
    this.mixer = null;
    this.morphMesh = null;
    this.up = new THREE.Vector3(0, 1, 0);
    this.forward = new THREE.Vector3(0, 0, 1);
    this.view = "front";
    this.radius = 1;
    this.center = new THREE.Vector3();
  }

  setAxes(up, forward) {
    this.up.fromArray(AXES[up || "+y"]);
    this.forward.fromArray(AXES[forward || "+z"]);
  }

  show(object) {
    if (this.object) this.scene.remove(this.object);
    this.object = object;
    this.scene.add(object);
    const box = new THREE.Box3().setFromObject(object);
    const sphere = box.getBoundingSphere(new THREE.Sphere());
    this.center.copy(sphere.center);
    this.radius = sphere.radius || 1;
    this.camera.near = this.radius / 100;
    this.camera.far = this.radius * 100;
    this.setView(this.view);
  }

  setView(which) {
    this.view = which;
    const side = new THREE.Vector3().crossVectors(this.up, this.forward).negate();
    const dir = which === "side" ? side : this.forward.clone();
    const dist = this.radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 1.05;
    this.camera.up.copy(this.up);
    this.camera.position.copy(this.center).addScaledVector(dir, dist);
    this.camera.lookAt(this.center);
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(this.center);
    this.controls.update();
  }

  material() {
    return new THREE.MeshStandardMaterial({ color: 0xd9b8a0, roughness: 0.65, metalness: 0.0, side: THREE.DoubleSide });
  }

  showGeometry(geometry) {
    for (const [name, attr] of Object.entries(geometry.attributes)) {
      // PLY "double" properties arrive as Float64Array, which WebGL cannot upload.
      if (attr.array instanceof Float64Array) {
        geometry.setAttribute(name, new THREE.BufferAttribute(new Float32Array(attr.array), attr.itemSize, attr.normalized));
      }
    }
    if (!geometry.attributes.normal) geometry.computeVertexNormals();
    this.mixer = null;
    this.morphMesh = null;
    this.show(new THREE.Mesh(geometry, this.material()));
  }

  showAnimation(gltf) {
    const root = gltf.scene;
    root.traverse((o) => {
      if (o.isMesh) {
        o.material = this.material();
        if (o.morphTargetInfluences) this.morphMesh = o;
      }
    });
    this.show(root);
    this.mixer = new THREE.AnimationMixer(root);
    const clip = gltf.animations[0];
    this.clip = clip;
    if (clip) this.mixer.clipAction(clip).play();
    return clip ? clip.duration : 0;
  }

  setTime(t) {
    if (this.mixer) this.mixer.setTime(t);
  }

  render() {
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  // Screen box (canvas CSS pixels) of the vertices that move most: the mouth region of a talking face.
  mouthBox(fraction = 0.03) {
    const mesh = this.morphMesh;
    if (!mesh || !this.clip) return null;
    const targets = mesh.geometry.morphAttributes.position || [];
    const track = this.clip.tracks.find((tr) => tr.name.endsWith("morphTargetInfluences"));
    if (!targets.length || !track) return null;
    const k = targets.length;
    const peak = new Float32Array(k);
    for (let i = 0; i < track.values.length; i++) peak[i % k] = Math.max(peak[i % k], Math.abs(track.values[i]));
    const n = mesh.geometry.attributes.position.count;
    const amp = new Float32Array(n);
    targets.forEach((attr, j) => {
      for (let v = 0; v < n; v++) amp[v] += peak[j] * Math.hypot(attr.getX(v), attr.getY(v), attr.getZ(v));
    });
    const order = Array.from(amp.keys()).sort((a, b) => amp[b] - amp[a]).slice(0, Math.max(8, Math.round(n * fraction)));
    const base = mesh.geometry.attributes.position;
    const p = new THREE.Vector3();
    const w = this.canvas.clientWidth, h = this.canvas.clientHeight;
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    mesh.updateMatrixWorld();
    for (const v of order) {
      p.fromBufferAttribute(base, v).applyMatrix4(mesh.matrixWorld).project(this.camera);
      const x = (p.x + 1) / 2 * w, y = (1 - p.y) / 2 * h;
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
    const pad = 6;
    return [Math.max(0, x0 - pad), Math.max(0, y0 - pad), Math.min(w, x1 + pad), Math.min(h, y1 + pad)];
  }
}

const viewer = new Viewer($("viewer"));
window.studio.viewer = viewer;
window.studio.mouthBox = () => viewer.mouthBox();
// RGBA pixels of the rendered canvas inside a box [x0, y0, x1, y1] (CSS pixels), for checks.
window.studio.pixels = (box) => {
  viewer.render();
  const c = document.createElement("canvas");
  const [x0, y0, x1, y1] = box.map(Math.round);
  c.width = x1 - x0; c.height = y1 - y0;
  const ctx = c.getContext("2d");
  const sx = viewer.canvas.width / viewer.canvas.clientWidth;
  ctx.drawImage(viewer.canvas, x0 * sx, y0 * sx, (x1 - x0) * sx, (y1 - y0) * sx, 0, 0, c.width, c.height);
  return Array.from(ctx.getImageData(0, 0, c.width, c.height).data);
};
const audioEl = $("audio");
let clockStart = null;

function frame() {
  requestAnimationFrame(frame);
  let t = null;
  if (state.duration > 0) {
    if (audioEl.src && !audioEl.paused) t = audioEl.currentTime;
    else if (state.playing && clockStart !== null) {
      t = (performance.now() - clockStart) / 1000;
      if (t >= state.duration) { state.playing = false; t = state.duration; updatePlay(); }
    }
    if (t !== null) {
      viewer.setTime(Math.min(t, state.duration));
      $("scrub").value = Math.min(1, t / state.duration);
      showTime(t);
    }
  }
  viewer.render();
}
requestAnimationFrame(frame);

function showTime(t) {
  $("time").textContent = `${t.toFixed(2)} / ${state.duration.toFixed(2)} s`;
}

// ------------------------------------------------------------------ messages
function showError(message) {
  state.error = message;
  const box = $("error");
  box.textContent = message;
  box.hidden = !message;
}

async function apiError(response) {
  try {
    const body = await response.json();
    return body.error || `${response.status} ${response.statusText}`;
  } catch (e) {
    return `${response.status} ${response.statusText}`;
  }
}

function showWarnings(list) {
  const box = $("warnings");
  box.replaceChildren(...(list || []).map((w) => Object.assign(document.createElement("div"), { textContent: `warning: ${w}` })));
}

// ------------------------------------------------------------------ inputs
function extension(name) {
  const m = /\.[^.]+$/.exec(name || "");
  return m ? m[0].toLowerCase() : "";
}

async function previewMesh(file) {
  const ext = extension(file.name);
  const buffer = await file.arrayBuffer();
  try {
    if (ext === ".obj") {
      const group = new OBJLoader().parse(new TextDecoder().decode(buffer));
      let geometry = null;
      group.traverse((o) => { if (o.isMesh && !geometry) geometry = o.geometry; });
      if (geometry) viewer.showGeometry(geometry);
    } else if (ext === ".ply") {
      viewer.showGeometry(new PLYLoader().parse(buffer));
    } else if (ext === ".glb") {
      const gltf = await new GLTFLoader().parseAsync(buffer, "");
      let geometry = null;
      gltf.scene.traverse((o) => { if (o.isMesh && !geometry) geometry = o.geometry; });
      if (geometry) viewer.showGeometry(geometry);
    }
  } catch (e) {
    console.warn("preview failed", e); // the server's inspect report gives the real message
  }
}

async function inspectMesh(file) {
  $("report").textContent = "inspecting...";
  const body = new FormData();
  body.append("mesh", file, file.name);
  const r = await fetch("/api/inspect", { method: "POST", body });
  if (!r.ok) {
    const msg = await apiError(r);
    $("report").textContent = "";
    showError(msg);
    state.inspect = null;
    return false;
  }
  const info = await r.json();
  state.inspect = info;
  $("report").textContent = info.text;
  $("report").classList.remove("muted");
  showWarnings(info.report.warnings);
  return true;
}

async function setMesh(file) {
  if (!file) return;
  state.mesh = file;
  $("mesh-name").textContent = file.name;
  showError("");
  viewer.setAxes($("up").value, $("forward").value);
  await previewMesh(file);
  const ok = await inspectMesh(file);
  state.meshOk = ok;
  updateRun();
}

function setAudio(file) {
  state.audio = file;
  $("audio-name").textContent = file ? file.name : "no audio yet";
  if (file) {
    audioEl.src = URL.createObjectURL(file);
  }
  updateRun();
}

function updateRun() {
  const hasSpeech = state.audio || $("text-input").value.trim();
  $("run").disabled = !(state.mesh && hasSpeech) || state.phase === "running";
}

for (const [dropId, inputId, setter] of [["mesh-drop", "mesh-input", setMesh], ["audio-drop", "audio-input", setAudio]]) {
  const drop = $(dropId);
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer.files.length) setter(e.dataTransfer.files[0]);
  });
  $(inputId).addEventListener("change", (e) => setter(e.target.files[0]));
}
$("text-input").addEventListener("input", updateRun);
for (const id of ["up", "forward"]) {
  $(id).addEventListener("change", () => { viewer.setAxes($("up").value, $("forward").value); viewer.setView(viewer.view); });
}

// ------------------------------------------------------------------ microphone
let recorder = null;
$("record").addEventListener("click", async () => {
  if (recorder && recorder.state === "recording") { recorder.stop(); return; }
  try {
    const stream = await navigator.mediaDevices.getUserMedia({ audio: true });
    const chunks = [];
    recorder = new MediaRecorder(stream);
    recorder.ondataavailable = (e) => chunks.push(e.data);
    recorder.onstop = async () => {
      stream.getTracks().forEach((t) => t.stop());
      $("record").textContent = "Record from microphone";
      const blob = new Blob(chunks, { type: recorder.mimeType });
      const wav = await toWav(blob);
      setAudio(new File([wav], "recording.wav", { type: "audio/wav" }));
      $("record-state").textContent = "recorded";
    };
    recorder.start();
    $("record").textContent = "Stop recording";
    $("record-state").textContent = "recording...";
  } catch (e) {
    showError(`microphone: ${e.message}`);
  }
});

// MediaRecorder gives webm/opus; the server reads WAV, so decode in the browser and write 16-bit PCM.
async function toWav(blob) {
  const ctx = new AudioContext();
  const audio = await ctx.decodeAudioData(await blob.arrayBuffer());
  const data = audio.getChannelData(0);
  const buf = new ArrayBuffer(44 + data.length * 2);
  const v = new DataView(buf);
  const str = (o, s) => [...s].forEach((c, i) => v.setUint8(o + i, c.charCodeAt(0)));
  str(0, "RIFF"); v.setUint32(4, 36 + data.length * 2, true); str(8, "WAVE"); str(12, "fmt ");
  v.setUint32(16, 16, true); v.setUint16(20, 1, true); v.setUint16(22, 1, true);
  v.setUint32(24, audio.sampleRate, true); v.setUint32(28, audio.sampleRate * 2, true);
  v.setUint16(32, 2, true); v.setUint16(34, 16, true); str(36, "data"); v.setUint32(40, data.length * 2, true);
  for (let i = 0; i < data.length; i++) v.setInt16(44 + 2 * i, Math.max(-1, Math.min(1, data[i])) * 32767, true);
  ctx.close();
  return buf;
}

// ------------------------------------------------------------------ jobs
$("job-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  showError("");
  const body = new FormData();
  body.append("mesh", state.mesh, state.mesh.name);
  const text = $("text-input").value.trim();
  if (state.audio) body.append("audio", state.audio, state.audio.name);
  else body.append("text", text);
  body.append("fps", $("fps").value);
  for (const id of ["units", "up", "forward"]) if ($(id).value) body.append(id, $(id).value);
  body.append("formats", "npz,glb");
  state.phase = "running";
  updateRun();
  $("progress-box").hidden = false;
  $("progress").value = 0;
  $("stage").textContent = "uploading";
  const r = await fetch("/api/jobs", { method: "POST", body });
  if (!r.ok) {
    state.phase = "failed";
    $("progress-box").hidden = true;
    showError(await apiError(r));
    updateRun();
    return;
  }
  const { id } = await r.json();
  follow(id);
});

function follow(id) {
  state.job = { id };
  const events = new EventSource(`/api/jobs/${id}/events`);
  events.addEventListener("job", async (e) => {
    const job = JSON.parse(e.data);
    state.job = job;
    $("progress").value = job.progress;
    $("stage").textContent = `${job.state}: ${job.stage}`;
    if (job.state === "done") { events.close(); await showResult(job); }
    else if (job.state === "failed" || job.state === "cancelled") {
      events.close();
      state.phase = "failed";
      showError(job.error || `job ${job.state}`);
      updateRun();
    }
  });
  events.onerror = () => { if (state.phase === "running") $("stage").textContent = "reconnecting..."; };
}

async function showResult(job) {
  const gltf = await new GLTFLoader().loadAsync(`/api/jobs/${job.id}/result.glb`);
  const frames = job.report && job.report.output ? job.report.output.frames / job.report.output.fps : 0;
  state.duration = viewer.showAnimation(gltf) || frames;
  viewer.setTime(0);
  showWarnings(job.warnings);
  if (job.audio) {
    audioEl.src = job.audio;
    audioEl.load();
  } else {
    audioEl.removeAttribute("src");
  }
  $("play").disabled = false;
  $("scrub").disabled = false;
  showTime(0);
  const links = $("downloads");
  links.hidden = false;
  for (const a of links.querySelectorAll("a")) {
    a.href = `/api/jobs/${job.id}/result.${a.dataset.format}`;
    a.download = `scantalk.${a.dataset.format}`;
    if (job.formats && !job.formats.includes(a.dataset.format) && state.viewOnly) a.hidden = true;
  }
  $("progress-box").hidden = true;
  state.phase = "done";
  updateRun();
}

// ------------------------------------------------------------------ transport
function updatePlay() {
  const playing = (audioEl.src && !audioEl.paused) || state.playing;
  $("play").textContent = playing ? "Pause" : "Play";
}

$("play").addEventListener("click", async () => {
  if (audioEl.src) {
    if (audioEl.paused) {
      if (audioEl.ended || audioEl.currentTime >= state.duration) audioEl.currentTime = 0;
      try { await audioEl.play(); } catch (e) { showError(`audio: ${e.message}`); }
    } else audioEl.pause();
  } else {
    state.playing = !state.playing;
    clockStart = performance.now() - Number($("scrub").value) * state.duration * 1000;
  }
  updatePlay();
});
audioEl.addEventListener("play", updatePlay);
audioEl.addEventListener("pause", updatePlay);
audioEl.addEventListener("seeked", () => { viewer.setTime(audioEl.currentTime); showTime(audioEl.currentTime); });
$("scrub").addEventListener("input", () => {
  const t = Number($("scrub").value) * state.duration;
  if (audioEl.src) audioEl.currentTime = t;
  clockStart = performance.now() - t * 1000;
  viewer.setTime(t);
  showTime(t);
});
window.studio.seek = (t) => {
  if (audioEl.src) { audioEl.pause(); audioEl.currentTime = t; }
  state.playing = false;
  viewer.setTime(t);
  $("scrub").value = t / state.duration;
  showTime(t);
  updatePlay();
};
$("view-front").addEventListener("click", () => viewer.setView("front"));
$("view-side").addEventListener("click", () => viewer.setView("side"));

// ------------------------------------------------------------------ view mode (scantalk view / ?job=ID)
const params = new URLSearchParams(location.search);
if (params.get("job")) {
  state.viewOnly = true;
  (async () => {
    const r = await fetch(`/api/jobs/${encodeURIComponent(params.get("job"))}`);
    if (!r.ok) { showError(await apiError(r)); return; }
    const job = await r.json();
    if (job.state === "done") await showResult(job);
    else follow(job.id);
  })();
}
