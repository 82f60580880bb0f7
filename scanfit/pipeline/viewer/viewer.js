// The report's interactive view of the learned body: each training subject's export (a GLB
// embedded in the page) plays its motion; a checkbox switches the correctives (the morph
// weights) off and on, a menu picks the subject. Needs three.bundle.js (window.SCANFIT_THREE).
// window.scanfitViewer exposes the state for the report's tests (ready, setTime, corrected).
(function () {
  const { THREE, GLTFLoader, OrbitControls } = window.SCANFIT_THREE;
  const root = document.getElementById("scanfit-viewer");
  const data = JSON.parse(document.getElementById("scanfit-viewer-data").textContent);
  const canvas = root.querySelector("canvas");
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setSize(canvas.width, canvas.height, false);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4f4f4);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x666666, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(1, 2, 3);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(35, canvas.width / canvas.height, 0.01, 100);
  const controls = new OrbitControls(camera, canvas);
  const clock = new THREE.Clock();
  const viewer = { ready: false, corrected: true, playing: true, mesh: null, mixer: null };
  window.scanfitViewer = viewer;

  function bytesOf(base64) {
    const raw = atob(base64), out = new Uint8Array(raw.length);
    for (let i = 0; i < raw.length; i++) out[i] = raw.charCodeAt(i);
    return out.buffer;
  }

  async function show(index) {
    viewer.ready = false;
    if (viewer.gltf) scene.remove(viewer.gltf.scene);
    const gltf = await new GLTFLoader().parseAsync(bytesOf(data.subjects[index].glb), "");
    gltf.scene.traverse((o) => {
      if (o.isSkinnedMesh) {
        viewer.mesh = o;
        o.frustumCulled = false;   // the bounding box is the dress pose's, not the motion's
        o.material = new THREE.MeshStandardMaterial({ color: 0xc8a58a, roughness: 0.7, side: THREE.DoubleSide });
      }
    });
    scene.add(gltf.scene);
    viewer.gltf = gltf;
    viewer.mixer = new THREE.AnimationMixer(gltf.scene);
    if (gltf.animations.length) viewer.mixer.clipAction(gltf.animations[0]).play();
    const box = new THREE.Box3().setFromObject(gltf.scene), centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3()).length();
    camera.position.set(centre.x + 0.15 * size, centre.y + 0.1 * size, centre.z + 1.6 * size);
    controls.target.copy(centre);
    controls.update();
    viewer.ready = true;
  }

  // With the correctives off, the morph weights are zeroed for the render only and put back:
  // the mixer writes a weight only when its own value changes, so it must find them as it left them.
  function draw() {
    const influences = viewer.mesh && viewer.mesh.morphTargetInfluences;
    const animated = influences && !viewer.corrected ? influences.slice() : null;
    if (animated) influences.fill(0);
    renderer.render(scene, camera);
    if (animated) animated.forEach((w, i) => { influences[i] = w; });
  }

  // Shows the motion at t seconds, paused (for a still view and the tests).
  viewer.setTime = function (t) {
    viewer.playing = false;
    root.querySelector(".scanfit-play").checked = false;
    viewer.mixer.setTime(t);
    draw();
  };

  const select = root.querySelector("select");
  data.subjects.forEach((s, i) => select.add(new Option(s.id, String(i))));
  select.addEventListener("change", () => show(Number(select.value)));
  root.querySelector(".scanfit-correctives").addEventListener("change", (e) => {
    viewer.corrected = e.target.checked;
    draw();
  });
  root.querySelector(".scanfit-play").addEventListener("change", (e) => { viewer.playing = e.target.checked; });
  renderer.setAnimationLoop(() => {
    const dt = clock.getDelta();
    if (viewer.mixer && viewer.playing) viewer.mixer.update(dt);
    draw();
  });
  show(0).catch((e) => { root.querySelector(".scanfit-status").textContent = `viewer: ${e}`; throw e; });
})();
