// The third-party part of viewer.html: the few three.js classes and the Spark classes the page uses,
// exported as one global (window.StructsplatViewerLib) by esbuild's IIFE build (tools/viewer/build.sh).
// The page's own code is structsplat/outputs/viewer_assets/viewer.js (not bundled, readable as it is).
export { Matrix4, PerspectiveCamera, Quaternion, Scene, Vector3, WebGLRenderer } from "three";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
export { SparkControls, SparkRenderer, SplatMesh } from "@sparkjsdev/spark";
