// The 3D preview: the skinned result, its skeleton, weight heat maps and a pose test.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const BACKGROUND = 0x0b0e11;

function heat(w, color) {
  // blue (0) -> green -> yellow -> red (1)
  color.setHSL((1 - w) * 0.66, 0.9, 0.35 + 0.2 * w);
  return color;
}

function boneColor(index, color) {
  return color.setHSL((index * 0.618034) % 1, 0.65, 0.55);
}

export class Viewer {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(BACKGROUND);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    this.controls = new OrbitControls(this.camera, canvas);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x334455, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(2, 4, 3);
    this.scene.add(sun);
    this.timer = new THREE.Timer();
    this.meshes = [];
    this.boneNames = [];
    this.mode = 'bone';
    this.selected = null;
    this.bent = null;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop(() => this.frame());
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  frame() {
    this.timer.update();
    const dt = this.timer.getDelta();
    if (this.mixer) this.mixer.update(dt);
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  async load(buffer) {
    if (this.root) this.scene.remove(this.root);
    if (this.helper) this.scene.remove(this.helper);
    const gltf = await new GLTFLoader().parseAsync(buffer, '');
    this.root = gltf.scene;
    this.scene.add(this.root);
    this.meshes = [];
    this.root.traverse((o) => { if (o.isSkinnedMesh) this.meshes.push(o); });
    const names = new Set();
    for (const mesh of this.meshes) {
      mesh.userData.original = mesh.material;
      mesh.material = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.85, side: THREE.DoubleSide });
      const count = mesh.geometry.attributes.position.count;
      mesh.geometry.setAttribute('color', new THREE.BufferAttribute(new Float32Array(count * 3), 3));
      mesh.skeleton.bones.forEach((b) => names.add(b.name));
      for (const bone of mesh.skeleton.bones) bone.userData.rest = bone.rotation.clone();
    }
    this.boneNames = [...names];
    this.helper = new THREE.SkeletonHelper(this.root);
    this.helper.material.depthTest = false;
    this.helper.material.transparent = true;
    this.scene.add(this.helper);
    this.animations = gltf.animations;
    this.mixer = new THREE.AnimationMixer(this.root);
    this.selected = this.boneNames[0] ?? null;
    this.frameCamera();
    this.recolor();
    return { bones: this.boneNames, animations: this.animations.map((a) => a.name || 'animation') };
  }

  frameCamera() {
    const box = new THREE.Box3().setFromObject(this.root);
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    const center = box.getCenter(new THREE.Vector3());
    this.camera.near = size / 1000;
    this.camera.far = size * 100;
    this.camera.position.copy(center).add(new THREE.Vector3(0, size * 0.15, size * 1.3));
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(center);
  }

  recolor() {
    const color = new THREE.Color();
    const index = new Map(this.boneNames.map((n, i) => [n, i]));
    for (const mesh of this.meshes) {
      if (this.mode === 'plain') { mesh.material = mesh.userData.original; continue; }
      if (mesh.material === mesh.userData.original) {
        mesh.material = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.85, side: THREE.DoubleSide });
      }
      const { skinIndex, skinWeight, color: colors } = mesh.geometry.attributes;
      const bones = mesh.skeleton.bones;
      for (let v = 0; v < skinIndex.count; v++) {
        let selectedWeight = 0, best = -1, bestWeight = -1;
        for (let k = 0; k < 4; k++) {
          const w = skinWeight.getComponent(v, k);
          const bone = bones[skinIndex.getComponent(v, k)];
          if (w <= 0 || !bone) continue;
          if (bone.name === this.selected) selectedWeight += w;
          if (w > bestWeight) { bestWeight = w; best = index.get(bone.name); }
        }
        if (this.mode === 'dominant') boneColor(best, color); else heat(selectedWeight, color);
        colors.setXYZ(v, color.r, color.g, color.b);
      }
      colors.needsUpdate = true;
    }
  }

  select(name) { this.selected = name; this.bend(0); this.recolor(); }

  setMode(mode) { this.mode = mode; this.recolor(); }

  bone(name) {
    for (const mesh of this.meshes) for (const b of mesh.skeleton.bones) if (b.name === name) return b;
    return null;
  }

  bend(degrees) {
    if (this.bent) this.bent.rotation.copy(this.bent.userData.rest);
    this.bent = this.bone(this.selected);
    if (!this.bent) return;
    this.bent.rotation.copy(this.bent.userData.rest);
    this.bent.rotateZ(THREE.MathUtils.degToRad(degrees));
  }

  play(name) {
    this.mixer.stopAllAction();
    const clip = this.animations.find((a) => (a.name || 'animation') === name);
    if (clip) this.mixer.clipAction(clip).play();
  }

  pick(clientX, clientY) {
    const rect = this.canvas.getBoundingClientRect();
    const pointer = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(pointer, this.camera);
    const hit = ray.intersectObjects(this.meshes, false)[0];
    if (!hit) return null;
    const { skinIndex, skinWeight } = hit.object.geometry.attributes;
    let best = null, bestWeight = -1;
    for (const v of [hit.face.a, hit.face.b, hit.face.c]) {
      for (let k = 0; k < 4; k++) {
        const w = skinWeight.getComponent(v, k);
        if (w > bestWeight) { bestWeight = w; best = hit.object.skeleton.bones[skinIndex.getComponent(v, k)]; }
      }
    }
    return best ? best.name : null;
  }

  // For tests and screenshots: how many pixels differ from the background, and a checksum.
  pixelStats() {
    this.renderer.render(this.scene, this.camera);
    const gl = this.renderer.getContext();
    const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const pixels = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
    const [br, bgc, bb] = pixels.slice(0, 3);  // a corner is always background
    let painted = 0, checksum = 0;
    for (let i = 0; i < pixels.length; i += 4) {
      if (Math.abs(pixels[i] - br) + Math.abs(pixels[i + 1] - bgc) + Math.abs(pixels[i + 2] - bb) > 12) painted++;
      checksum = (checksum * 31 + pixels[i] + 7 * pixels[i + 1] + 13 * pixels[i + 2]) % 1000000007;
    }
    return { painted, total: w * h, checksum };
  }
}
