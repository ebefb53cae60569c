// The 3D view of a fit's report.html: fit.glb (inlined as base64 in <script id="fit-glb">) drawn
// with three.js (the THREEVIEW global of assets/viewer/three-viewer.min.js), orbit and zoom with
// the mouse, starting from the photo's viewpoint: the GLB's camera node, with the fitted
// camera's focal lengths and principal point (window.DIG_CAMERA, params.json) as a view offset; drawn at window.DIG_VIEW_SIZE
// ([width, height] CSS pixels, the size the page shows overlay.png at).
(function () {
  "use strict";
  const V = window.THREEVIEW;
  const box = document.getElementById("view3d");
  const status = document.getElementById("view3d-status");

  function fail(msg) {
    box.dataset.state = "failed";
    status.textContent = "3D view unavailable: " + msg;
  }

  function glbBytes() {
    const s = atob(document.getElementById("fit-glb").textContent.trim());
    const out = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out.buffer;
  }

  // the fitted pinhole camera as a three.js frustum: the full frustum centred on the optical axis,
  // the photo a window of it (setViewOffset), so an off-centre principal point is kept
  function applyIntrinsics(camera, c) {
    const fullW = 2 * Math.max(c.cx, c.width - c.cx), fullH = 2 * Math.max(c.cy, c.height - c.cy);
    camera.fov = 2 * Math.atan(fullH / (2 * c.fy)) * 180 / Math.PI;
    camera.aspect = (fullW * c.fy) / (fullH * c.fx);
    camera.setViewOffset(fullW, fullH, fullW / 2 - c.cx, fullH / 2 - c.cy, c.width, c.height);
  }

  function start(gltf) {
    const cam = window.DIG_CAMERA;
    const [canvasWidth, height] = window.DIG_VIEW_SIZE || [520, 520];  // the overlay's size on the page
    const aspect = canvasWidth / height;

    const renderer = new V.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setSize(canvasWidth, height);
    renderer.setClearColor(new V.Color(0x20262e));
    box.insertBefore(renderer.domElement, status);

    const scene = gltf.scene;
    scene.updateMatrixWorld(true);
    const camera = new V.PerspectiveCamera(gltf.cameras.length ? gltf.cameras[0].fov : 30, aspect, 0.01, 1000);
    if (gltf.cameras.length) {  // the GLB's camera node: its place and orientation in the scene
      const src = gltf.cameras[0];
      src.updateMatrixWorld(true);
      src.matrixWorld.decompose(camera.position, camera.quaternion, camera.scale);
    }
    if (cam) applyIntrinsics(camera, cam);
    camera.updateProjectionMatrix();

    scene.add(new V.HemisphereLight(0xffffff, 0x404040, 1.6));
    const head = new V.DirectionalLight(0xffffff, 2.2);  // a light at the viewer, turning with it
    head.position.set(0.3, 0.5, 0);
    camera.add(head);
    camera.add(head.target);
    head.target.position.set(0, 0, -1);
    scene.add(camera);

    // orbit about the point on the optical axis at the depth of the scene's centre, so the first
    // view is the photo's
    const forward = new V.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
    const centre = new V.Box3().setFromObject(scene).getCenter(new V.Vector3());
    const depth = Math.max(centre.clone().sub(camera.position).dot(forward), 0.1);
    const controls = new V.OrbitControls(camera, renderer.domElement);
    controls.target.copy(camera.position).addScaledVector(forward, depth);
    controls.update();
    controls.saveState();

    const draw = () => renderer.render(scene, camera);
    controls.addEventListener("change", draw);
    document.getElementById("view3d-reset").addEventListener("click", () => { controls.reset(); draw(); });
    for (const input of document.querySelectorAll("input[data-node]")) {
      input.addEventListener("change", () => {
        const node = scene.getObjectByName(input.dataset.node);
        if (node) { node.visible = input.checked; draw(); }
      });
    }
    draw();
    box.dataset.state = "rendered";
    status.textContent = "drag: orbit · wheel: zoom · right drag: pan";
  }

  if (!V) { fail("the viewer script did not load"); return; }
  try {
    new V.GLTFLoader().parse(glbBytes(), "", (gltf) => {
      try { start(gltf); } catch (e) { fail(e.message || String(e)); }
    }, (e) => fail("fit.glb: " + (e.message || String(e))));
  } catch (e) {
    fail(e.message || String(e));
  }
})();
