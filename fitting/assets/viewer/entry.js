export { WebGLRenderer, PerspectiveCamera, Scene, Color, AmbientLight, HemisphereLight, DirectionalLight, Box3, Vector3, ACESFilmicToneMapping, SRGBColorSpace } from 'three';
export { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
