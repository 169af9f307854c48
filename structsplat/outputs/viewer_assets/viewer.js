// structsplat's viewer page (structsplat/io/viewer.py inlines this file into viewer.html).
//
// Conventions (docs/conventions.md): the Gaussians stay in the world frame of the files (the first source
// camera's OpenCV frame: x right, y down, z forward); nothing moves them. A source camera with
// world-to-camera w2c = [R | t] (OpenCV) becomes the three.js camera whose camera-to-world matrix is
// inverse(w2c) · diag(1, -1, -1, 1): three.js cameras look down -z with y up, so the OpenCV y (down) and
// z (forward) axes flip and x stays: a proper rotation (det +1), hence no mirror. The projection matrix
// is built from K (fx, fy, cx, cy), scaled so that the image height fills the window height.
//
// What a test can use: window.structsplatReady (true once the current view is drawn with its sorted
// splats), window.structsplatError (a message when the page cannot show the scene), window.structsplat
// (setCamera(i), cameras, mode(name)), and the URL hash "#camera=I" (and "ui=0" to hide the panel).
(function () {
  "use strict";
  const L = window.StructsplatViewerLib;
  const config = JSON.parse(document.getElementById("structsplat-config").textContent);
  const cameras = config.cameras || [];
  const ui = document.getElementById("panel");
  const status = document.getElementById("status");
  window.structsplatReady = false;
  window.structsplatError = null;

  function fail(message) {
    window.structsplatError = String(message);
    status.textContent = "cannot show the scene: " + message;
    status.className = "error";
  }

  window.addEventListener("error", (e) => fail(e.message || e));
  window.addEventListener("unhandledrejection", (e) => fail((e.reason && e.reason.message) || e.reason));

  const probe = document.createElement("canvas").getContext("webgl2");
  if (!probe) {
    fail("this browser has no WebGL2");
    return;
  }

  const canvas = document.getElementById("view");
  const renderer = new L.WebGLRenderer({ canvas, antialias: false, alpha: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x000000, 1); // black background, as our rasteriser
  const scene = new L.Scene();
  let needsRender = true;
  // preBlurAmount 0.3: the 0.3 px² low-pass of classic 3DGS (gsplat's eps2d); blurAmount 0: no second blur with
  // its opacity compensation (Spark's default 0.3 is gsplat's antialiased mode, which fades splats under a
  // pixel; the model is trained in classic mode: docs/viewer.md); z-sorted, as our rasteriser;
  // extended splats (float32 centres, float16 colours and log scales) rather than Spark's 16-byte packing
  // (8-bit log scales, 16-bit centres): 1-2 dB closer to our CPU render (docs/viewer.md)
  const spark = new L.SparkRenderer({ renderer, preBlurAmount: 0.3, blurAmount: 0, sortRadial: false, accumExtSplats: true, onDirty: () => { needsRender = true; } });
  scene.add(spark);

  const camera = new L.PerspectiveCamera(50, 1, config.near, config.far);
  let intrinsics = null; // the K of the last source camera jumped to: {fx, fy, cx, cy, width, height}
  let stableFrames = 0;

  function applyProjection() {
    const w = canvas.clientWidth || window.innerWidth;
    const h = canvas.clientHeight || window.innerHeight;
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    const k = intrinsics || { fx: h, fy: h, cx: w / 2, cy: h / 2, width: w, height: h };
    camera.fov = (2 * Math.atan(k.height / (2 * k.fy)) * 180) / Math.PI;
    camera.updateProjectionMatrix(); // near and far
    const s = h / k.height; // the image height fills the window height
    const fx = k.fx * s;
    const fy = k.fy * s;
    const cx = w / 2 + (k.cx - k.width / 2) * s;
    const cy = h / 2 + (k.cy - k.height / 2) * s;
    const p = camera.projectionMatrix.elements; // column-major
    p[0] = (2 * fx) / w;
    p[5] = (2 * fy) / h;
    p[8] = 1 - (2 * cx) / w; // pixel u = fx x / z + cx; pixel (0, 0) is the top-left corner
    p[9] = (2 * cy) / h - 1; // pixel v grows downwards, NDC y upwards
    camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
    changed();
  }

  function changed() {
    needsRender = true;
    window.structsplatReady = false;
    stableFrames = 0;
  }

  // ---------------------------------------------------------------------------------------- controls
  let mode = "orbit";
  let orbit = null;
  let fly = null;
  const target = config.target ? new L.Vector3().fromArray(config.target) : null;

  function makeOrbit(distance) {
    if (orbit) orbit.dispose();
    const forward = new L.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
    orbit = new L.OrbitControls(camera, canvas);
    orbit.enableDamping = true;
    orbit.dampingFactor = 0.15; // settles in fewer frames than three.js's 0.05 (software WebGL draws few a second)
    orbit.target.copy(camera.position).addScaledVector(forward, distance);
    orbit.addEventListener("change", changed);
    orbit.update();
  }

  function setMode(name) {
    mode = name === "fly" ? "fly" : "orbit";
    if (mode === "fly") {
      if (orbit) orbit.dispose();
      orbit = null;
      fly = fly || new L.SparkControls({ canvas });
    } else {
      makeOrbit(orbitDistance());
    }
    document.getElementById("mode").textContent = mode === "fly" ? "fly (WASD, drag)" : "orbit (drag, scroll)";
    changed();
  }

  function orbitDistance() {
    const forward = new L.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
    const d = target ? target.clone().sub(camera.position).dot(forward) : 0;
    return d > 1e-6 ? d : 1;
  }

  // ------------------------------------------------------------------------------------------ cameras
  function setCamera(i) {
    const c = cameras[i];
    if (!c) return false;
    const w2c = new L.Matrix4();
    w2c.set(...c.w2c[0], ...c.w2c[1], ...c.w2c[2], ...c.w2c[3]); // row-major, as in cameras.json
    const c2w = w2c.clone().invert().multiply(new L.Matrix4().makeScale(1, -1, -1)); // OpenCV -> three.js axes
    const scale = new L.Vector3();
    c2w.decompose(camera.position, camera.quaternion, scale);
    camera.up.set(0, 1, 0).applyQuaternion(camera.quaternion); // the camera's own up: orbiting keeps its roll
    camera.updateMatrixWorld(true);
    intrinsics = { fx: c.K[0][0], fy: c.K[1][1], cx: c.K[0][2], cy: c.K[1][2], width: c.width, height: c.height };
    applyProjection();
    if (mode === "orbit") makeOrbit(orbitDistance());
    for (const [j, b] of buttons.entries()) b.classList.toggle("active", j === i);
    current = i;
    return true;
  }

  const list = document.getElementById("cameras");
  const buttons = cameras.map((c, i) => {
    const b = document.createElement("button");
    b.textContent = c.name;
    b.title = "jump to source camera " + i;
    b.addEventListener("click", () => {
      location.hash = "camera=" + i + (hashParams().get("ui") === "0" ? "&ui=0" : "");
    });
    list.appendChild(b);
    return b;
  });
  let current = -1;

  function hashParams() {
    return new URLSearchParams(location.hash.replace(/^#/, ""));
  }

  function applyHash() {
    const params = hashParams();
    ui.hidden = params.get("ui") === "0";
    const i = Number.parseInt(params.get("camera") ?? "0", 10);
    if (Number.isFinite(i) && i !== current) setCamera(i);
  }

  document.getElementById("mode").addEventListener("click", () => setMode(mode === "orbit" ? "fly" : "orbit"));
  window.addEventListener("hashchange", applyHash);
  window.addEventListener("resize", applyProjection);
  window.addEventListener("keydown", (e) => {
    if (e.key === "h") ui.hidden = !ui.hidden;
  });
  window.structsplat = {
    cameras: cameras.map((c) => c.name),
    setCamera: (i) => setCamera(i),
    mode: (name) => setMode(name),
  };

  // ---------------------------------------------------------------------------------------- the scene
  function sceneBytes() {
    const text = document.getElementById("structsplat-scene").textContent.trim();
    if (!text) return null;
    const raw = atob(text);
    const bytes = new Uint8Array(raw.length);
    for (let i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
    return bytes;
  }

  const bytes = sceneBytes();
  const source = config.scene || {};
  const mesh = bytes
    ? new L.SplatMesh({ fileBytes: bytes, fileName: source.name || "scene.spz", extSplats: true })
    : new L.SplatMesh({ url: source.url, fileName: source.name || source.url, extSplats: true });
  scene.add(mesh);
  mesh.initialized.then(
    () => {
      status.textContent = cameras.length ? "" : "no source cameras: the view starts at the world origin";
      changed();
    },
    (err) => fail((err && err.message) || err),
  );

  camera.position.set(0, 0, 0);
  camera.quaternion.set(1, 0, 0, 0); // the world (OpenCV) frame seen from its origin, y down
  camera.up.set(0, -1, 0);
  applyHash();
  if (current < 0) {
    applyProjection();
    setMode("orbit");
  } else {
    setMode("orbit");
  }

  // ----------------------------------------------------------------------------------------- the loop
  let last = performance.now();
  function frame(now) {
    const dt = Math.min(0.1, (now - last) / 1000);
    last = now;
    if (mode === "fly" && fly && fly.update(camera)) changed();
    if (orbit) orbit.update(dt);
    if (needsRender) {
      needsRender = false;
      renderer.render(scene, camera); // Spark decides here whether the view moved enough to sort again
    }
    // ready: the mesh is loaded, the view has not changed since the last frame drawn, and Spark has no sort
    // running or pending (it re-sorts only past 0.001 units or about 2.6 degrees; a frame in between is
    // drawn for the current camera with the order of a nearby view); then one more frame is drawn
    const settled = mesh.isInitialized && !needsRender && !spark.sorting && !spark.sortDirty;
    stableFrames = settled ? stableFrames + 1 : 0;
    if (stableFrames === 1) needsRender = true; // draw once more with the finished order
    if (stableFrames === 2 && !window.structsplatReady) {
      window.structsplatReady = true;
      document.body.dataset.ready = "true";
    }
    requestAnimationFrame(frame);
  }
  requestAnimationFrame(frame);
})();
