// The three.js the report's viewer and the export tests use, bundled into one classic script
// (scanfit/pipeline/viewer/three.bundle.js) so a page opened from file:// needs no module loader.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

window.SCANFIT_THREE = { THREE, GLTFLoader, OrbitControls };
