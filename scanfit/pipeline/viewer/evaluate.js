// three.js's own evaluation of an exported body, for the export tests and bench: load a glTF,
// set its animation to a time, and read back every vertex as three.js skins and morphs it.
// Needs three.bundle.js (window.SCANFIT_THREE) loaded first; no WebGL is used.
(function () {
  const { THREE, GLTFLoader } = window.SCANFIT_THREE;
  const state = {};

  // Loads url; resolves to {vertices, joints, targets, sets, duration}.
  // Copies of every JOINTS_n/WEIGHTS_n set, taken before the scene is built: GLTFLoader
  // renormalises JOINTS_0's weights to sum to one in place, in the shared buffer.
  function rawSetsPlugin(sets) {
    return (parser) => ({
      name: "scanfit_raw_influence_sets",
      beforeRoot: async () => {
        const attributes = parser.json.meshes[0].primitives[0].attributes;
        for (let n = 0; `JOINTS_${n}` in attributes; n++) {
          const joints = await parser.getDependency("accessor", attributes[`JOINTS_${n}`]);
          const weights = await parser.getDependency("accessor", attributes[`WEIGHTS_${n}`]);
          sets.push({ joints: joints.clone(), weights: weights.clone() });
        }
      },
    });
  }

  // Loads url; resolves to {vertices, joints, targets, sets, duration}.
  window.scanfitLoad = async function (url) {
    const sets = [];
    const gltf = await new GLTFLoader().register(rawSetsPlugin(sets)).loadAsync(url);
    let mesh = null;
    gltf.scene.traverse((o) => { if (o.isSkinnedMesh) mesh = o; });
    if (!mesh) throw new Error(`${url}: no skinned mesh`);
    state.gltf = gltf;
    state.mesh = mesh;
    state.sets = sets;
    state.mixer = new THREE.AnimationMixer(gltf.scene);
    state.action = null;
    if (gltf.animations.length) {
      state.action = state.mixer.clipAction(gltf.animations[0]);
      state.action.setLoop(THREE.LoopOnce);
      state.action.clampWhenFinished = true;
      state.action.play();
    }
    return {
      vertices: mesh.geometry.attributes.position.count, joints: mesh.skeleton.bones.length,
      targets: (mesh.morphTargetInfluences || []).length, sets: sets.length,
      duration: gltf.animations.length ? gltf.animations[0].duration : 0,
    };
  };

  // Every JOINTS_n/WEIGHTS_n set (three.js itself blends JOINTS_0 only, renormalised).
  function allSetsPosition(mesh, i, target) {
    THREE.Mesh.prototype.getVertexPosition.call(mesh, i, target);   // morph targets only
    const base = target.clone().applyMatrix4(mesh.bindMatrix);
    const bones = mesh.skeleton.bones, inverses = mesh.skeleton.boneInverses;
    const m = new THREE.Matrix4(), v = new THREE.Vector3();
    target.set(0, 0, 0);
    for (const set of state.sets) {
      for (let k = 0; k < 4; k++) {
        const w = set.weights.getComponent(i, k);
        if (w === 0) continue;
        const j = set.joints.getComponent(i, k);
        m.multiplyMatrices(bones[j].matrixWorld, inverses[j]);
        target.addScaledVector(v.copy(base).applyMatrix4(m), w);
      }
    }
    return target.applyMatrix4(mesh.bindMatrixInverse);
  }

  // Vertex positions (V * 3 numbers) at animation time t seconds; zeroMorphs sets every morph
  // weight to 0 after the animation; allSets blends every influence set instead of three.js's four.
  window.scanfitVertices = function (t, zeroMorphs, allSets) {
    const mesh = state.mesh;
    if (state.action) state.mixer.setTime(t);
    if (zeroMorphs && mesh.morphTargetInfluences) mesh.morphTargetInfluences.fill(0);
    state.gltf.scene.updateMatrixWorld(true);
    const n = mesh.geometry.attributes.position.count, out = new Array(3 * n), p = new THREE.Vector3();
    for (let i = 0; i < n; i++) {
      if (allSets) allSetsPosition(mesh, i, p); else mesh.getVertexPosition(i, p);
      out[3 * i] = p.x; out[3 * i + 1] = p.y; out[3 * i + 2] = p.z;
    }
    return out;
  };
})();
