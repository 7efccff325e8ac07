// The 3D preview: the skinned result, its skeleton with the selected bone highlighted, weight views
// (selected bone, dominant bone, difference from the file's own weights), weights under the cursor,
// a pose test about a chosen axis and stock poses found from the rig's shape.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const BACKGROUND = 0x0b0e11;
const HIGHLIGHT = 0xff7a3d;
const INFLUENCES = 4;  // three.js reads the first skinIndex/skinWeight set: four bones per vertex
const HEAT_HUE_SPAN = 0.66;  // hue turns from blue (0.66) at weight 0 to red (0) at weight 1
const THREE_QUARTER = new THREE.Vector3(0.75, 0.35, 1).normalize();  // from the model's front-right, a little above
const FRAME_MARGIN = 1.05;  // the model's box plus 5% fills the view
const ORBIT_STEP_RAD = THREE.MathUtils.degToRad(10);
const ZOOM_STEP = 1.15;
const LIMB_SEGMENT_SHARE = 0.2;  // a limb's upper bone (upper arm, thigh) carries at least this share of its length
const LEG_ZONE = 0.6;  // limbs that branch off below 60% of the rig's height and point down are legs
const STEEP_LEG = 0.85;  // a limb this close to straight down is a leg wherever it branches (a quadruped's)
const ARM_RAISE_SHARE = 0.9;  // arms up lifts the upper arm 90% of the way to vertical
const SQUAT_THIGH_RAD = THREE.MathUtils.degToRad(80);
const SQUAT_KNEE_RAD = THREE.MathUtils.degToRad(100);
const TWIST_FOREARM_RAD = THREE.MathUtils.degToRad(90);
const TWIST_SPINE_RAD = THREE.MathUtils.degToRad(45);
const VOLUME_MAGIC = 'HSVOL\u0000\u0001\u0000';  // worker/formats/volume.py
const HEAT_LEVELS = 255;  // a stored heat byte is heat * 255
const SLICE_HALF_VOXELS = 1;  // the heat slice is 3 voxels thick, centred on the selected joint
const BODY_POINT_SHARE = 0.35;  // the body's points are this fraction of a voxel, the slice's a whole one

/** The heat colour of a weight in 0..1: blue, green, yellow, red. The legend is drawn with it too. */
export function heat(w, color = new THREE.Color()) {
  return color.setHSL((1 - w) * HEAT_HUE_SPAN, 0.9, 0.35 + 0.2 * w);
}

export function boneColor(index, color = new THREE.Color()) {
  return color.setHSL((index * 0.618034) % 1, 0.65, 0.55);
}

/** Per vertex bone indices (into `bones`) and weights of every skinned mesh in a loaded glTF, keyed by
 * glTF mesh/primitive, with the bones in the file's own names (three.js sanitizes object names). */
function readSkins(gltf) {
  const json = gltf.parser.json;
  const assoc = gltf.parser.associations;
  const bones = [];
  const index = new Map();
  const meshes = [];
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) meshes.push(o); });
  for (const mesh of meshes) {
    for (const bone of mesh.skeleton.bones) {
      if (!bone || index.has(bone)) continue;
      const node = assoc.get(bone)?.nodes;
      index.set(bone, bones.length);
      bones.push({ name: node !== undefined ? (json.nodes[node].name ?? `node ${node}`) : bone.name, object: bone });
    }
  }
  const skins = new Map();
  for (const mesh of meshes) {
    const { skinIndex, skinWeight } = mesh.geometry.attributes;
    const count = skinIndex.count;
    const joint = new Int32Array(count * INFLUENCES).fill(-1);
    const weight = new Float32Array(count * INFLUENCES);
    for (let v = 0; v < count; v++) {
      for (let k = 0; k < INFLUENCES; k++) {
        const w = skinWeight.getComponent(v, k);
        const bone = mesh.skeleton.bones[skinIndex.getComponent(v, k)];
        if (w > 0 && bone) { joint[v * INFLUENCES + k] = index.get(bone); weight[v * INFLUENCES + k] = w; }
      }
    }
    const a = assoc.get(mesh) || {};
    skins.set(`${a.meshes}/${a.primitives}`, { mesh, joint, weight, count });
  }
  return { bones, skins, meshes };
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
    this.bones = [];
    this.mode = 'bone';
    this.selected = -1;
    this.comparison = null;
    this.onchange = () => {};
    this.highlight = this.makeHighlight();
    this.scene.add(this.highlight);
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop(() => this.frame());
  }

  get boneNames() { return this.bones.map((b) => b.name); }

  get selectedName() { return this.bones[this.selected]?.name ?? null; }

  makeHighlight() {
    const material = { color: HIGHLIGHT, depthTest: false, transparent: true };
    const group = new THREE.Group();
    group.renderOrder = 10;
    this.joint = new THREE.Mesh(new THREE.OctahedronGeometry(1), new THREE.MeshBasicMaterial(material));
    this.segments = new THREE.LineSegments(new THREE.BufferGeometry(), new THREE.LineBasicMaterial(material));
    this.joint.renderOrder = this.segments.renderOrder = 10;
    group.add(this.joint, this.segments);
    group.visible = false;
    return group;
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
    if (this.mixer) this.mixer.update(this.timer.getDelta());
    this.controls.update();
    this.updateHighlight();
    this.renderer.render(this.scene, this.camera);
  }

  async load(buffer) {
    if (this.root) this.scene.remove(this.root, this.helper);
    const gltf = await new GLTFLoader().parseAsync(buffer, '');
    this.root = gltf.scene;
    this.scene.add(this.root);
    const { bones, skins, meshes } = readSkins(gltf);
    this.bones = bones;
    this.skins = skins;
    this.meshes = meshes;
    this.comparison = null;
    this.dropVolume();
    const index = new Map(bones.map((b, i) => [b.object, i]));
    for (const bone of bones) {
      let up = bone.object.parent;
      while (up && !index.has(up)) up = up.parent;
      bone.parent = up ? index.get(up) : -1;
      bone.children = [];
      bone.weight = 0;
      bone.rest = bone.object.quaternion.clone();
      bone.restPosition = bone.object.position.clone();
      bone.restScale = bone.object.scale.clone();
    }
    bones.forEach((b, i) => { if (b.parent >= 0) bones[b.parent].children.push(i); });
    for (const { joint, weight } of skins.values()) {
      for (let i = 0; i < joint.length; i++) if (joint[i] >= 0) bones[joint[i]].weight += weight[i];
    }
    for (const mesh of meshes) {
      mesh.userData.original = mesh.material;
      mesh.userData.painted = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.85, side: THREE.DoubleSide });
      const count = mesh.geometry.attributes.position.count;
      mesh.geometry.setAttribute('color', new THREE.BufferAttribute(new Float32Array(count * 3), 3));
    }
    this.helper = new THREE.SkeletonHelper(this.root);
    Object.assign(this.helper.material, { depthTest: false, transparent: true, opacity: 0.45 });
    this.scene.add(this.helper);
    this.animations = gltf.animations;
    this.mixer = new THREE.AnimationMixer(this.root);
    this.root.updateMatrixWorld(true);
    this.rig = this.findLimbs();
    const heaviest = bones.reduce((best, b, i) => (b.weight > (bones[best]?.weight ?? -1) ? i : best), -1);
    this.selected = heaviest;
    this.frameCamera();
    this.recolor();
    return { bones, animations: this.animations.map((a) => a.name || 'animation') };
  }

  /** The weights the uploaded file came with, read by the same loader; returns the agreement figures
   * (1 - half the L1 distance between the two weight rows, averaged over vertices) or null when the file
   * has no skin or its meshes do not line up with the result's. */
  async compareWith(buffer) {
    const original = readSkins(await new GLTFLoader().parseAsync(buffer, ''));
    if (!original.skins.size) return null;
    const byName = new Map(this.bones.map((b, i) => [b.name, i]));
    const toOurs = original.bones.map((b) => byName.get(b.name) ?? -1);
    const row = new Float32Array(this.bones.length);
    let total = 0, vertices = 0, close = 0;
    const diffs = new Map();
    for (const [key, ours] of this.skins) {
      const theirs = original.skins.get(key);
      if (!theirs || theirs.count !== ours.count) return null;
      const diff = new Float32Array(ours.count);
      for (let v = 0; v < ours.count; v++) {
        let unmatched = 0;
        for (let k = 0; k < INFLUENCES; k++) {
          const i = v * INFLUENCES + k;
          if (ours.joint[i] >= 0) row[ours.joint[i]] += ours.weight[i];
          if (theirs.joint[i] < 0) continue;
          if (toOurs[theirs.joint[i]] >= 0) row[toOurs[theirs.joint[i]]] -= theirs.weight[i];
          else unmatched += theirs.weight[i];
        }
        let l1 = unmatched;
        for (let k = 0; k < INFLUENCES; k++) {
          for (const j of [ours.joint[v * INFLUENCES + k], toOurs[theirs.joint[v * INFLUENCES + k]] ?? -1]) {
            if (j >= 0) { l1 += Math.abs(row[j]); row[j] = 0; }
          }
        }
        diff[v] = Math.min(1, l1 / 2);
        total += diff[v];
        if (diff[v] <= 0.2) close++;
        vertices++;
      }
      diffs.set(ours.mesh, diff);
    }
    this.comparison = { diffs, agreement: 1 - total / vertices, close: close / vertices, vertices };
    if (this.mode === 'diff') this.recolor();
    return this.comparison;
  }

  frameCamera() {
    if (!this.root) return;
    this.stopPose();
    // The nearest camera on the three-quarter line that sees all eight corners of the model's box:
    // each corner, at (x right, y up, z toward the camera) from the centre, needs d >= z + |x| / tan(half fov).
    const box = new THREE.Box3().setFromObject(this.root);
    const center = box.getCenter(new THREE.Vector3());
    const radius = box.getSize(new THREE.Vector3()).length() / 2 || 1;
    const vfov = THREE.MathUtils.degToRad(this.camera.fov);
    const hfov = 2 * Math.atan(Math.tan(vfov / 2) * this.camera.aspect);
    const right = new THREE.Vector3(0, 1, 0).cross(THREE_QUARTER).normalize();
    const up = THREE_QUARTER.clone().cross(right);
    let distance = 0;
    for (let corner = 0; corner < 8; corner++) {
      const p = new THREE.Vector3(corner & 1 ? box.max.x : box.min.x, corner & 2 ? box.max.y : box.min.y, corner & 4 ? box.max.z : box.min.z).sub(center);
      const z = p.dot(THREE_QUARTER);
      distance = Math.max(distance, z + (FRAME_MARGIN * Math.abs(p.dot(right))) / Math.tan(hfov / 2), z + (FRAME_MARGIN * Math.abs(p.dot(up))) / Math.tan(vfov / 2));
    }
    distance = distance || 1;
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.position.copy(center).addScaledVector(THREE_QUARTER, distance);
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(center);
    this.controls.update();
    this.highlightSize = radius * 0.02;
  }

  /** Keyboard orbit: arrows turn about the target, +/- move in and out. Returns whether it used the key. */
  orbitKey(key) {
    const offset = this.camera.position.clone().sub(this.controls.target);
    const spherical = new THREE.Spherical().setFromVector3(offset);
    if (key === 'ArrowLeft') spherical.theta -= ORBIT_STEP_RAD;
    else if (key === 'ArrowRight') spherical.theta += ORBIT_STEP_RAD;
    else if (key === 'ArrowUp') spherical.phi = Math.max(0.05, spherical.phi - ORBIT_STEP_RAD);
    else if (key === 'ArrowDown') spherical.phi = Math.min(Math.PI - 0.05, spherical.phi + ORBIT_STEP_RAD);
    else if (key === '+' || key === '=') spherical.radius /= ZOOM_STEP;
    else if (key === '-') spherical.radius *= ZOOM_STEP;
    else return false;
    this.camera.position.copy(this.controls.target).add(offset.setFromSpherical(spherical));
    this.camera.lookAt(this.controls.target);
    return true;
  }

  weightsOf(mesh) {
    for (const skin of this.skins.values()) if (skin.mesh === mesh) return skin;
    return null;
  }

  recolor() {
    const color = new THREE.Color();
    const method = this.mode === 'method' && this.volume;
    for (const mesh of this.meshes) mesh.visible = !method;
    if (this.volume) this.volume.group.visible = Boolean(method);
    if (method) {
      // The engine voxelized the mesh as bound (its bind pose), which a file's rest pose may not be.
      this.stopPose();
      for (const mesh of this.meshes) mesh.skeleton.pose();
      this.root.updateMatrixWorld(true);
      this.bindPosed = true;
      this.drawVolume();
      return;
    }
    if (this.bindPosed) this.stopPose();
    for (const mesh of this.meshes) {
      mesh.material = this.mode === 'plain' ? mesh.userData.original : mesh.userData.painted;
      if (this.mode === 'plain') continue;
      const { joint, weight, count } = this.weightsOf(mesh);
      const diff = this.comparison?.diffs.get(mesh);
      const colors = mesh.geometry.attributes.color;
      for (let v = 0; v < count; v++) {
        let selectedWeight = 0, best = -1, bestWeight = 0;
        for (let k = v * INFLUENCES; k < (v + 1) * INFLUENCES; k++) {
          if (joint[k] === this.selected) selectedWeight += weight[k];
          if (weight[k] > bestWeight) { bestWeight = weight[k]; best = joint[k]; }
        }
        if (this.mode === 'dominant') boneColor(best, color);
        else if (this.mode === 'diff') heat(diff ? diff[v] : 0, color);
        else heat(selectedWeight, color);
        colors.setXYZ(v, color.r, color.g, color.b);
      }
      colors.needsUpdate = true;
    }
  }

  select(index) {
    this.selected = index;
    this.recolor();
    this.onchange();
  }

  setMode(mode) { this.mode = mode; this.recolor(); }

  updateHighlight() {
    const bone = this.bones[this.selected];
    this.highlight.visible = Boolean(bone);
    if (!bone) return;
    const at = bone.object.getWorldPosition(new THREE.Vector3());
    this.joint.position.copy(at);
    this.joint.scale.setScalar(this.highlightSize || 0.02);
    const points = bone.children.flatMap((c) => [at, this.bones[c].object.getWorldPosition(new THREE.Vector3())]);
    this.segments.geometry.setFromPoints(points);
  }

  /** Where the selected joint is drawn, in CSS pixels of the canvas, or null when behind the camera. */
  selectedOnScreen() {
    const bone = this.bones[this.selected];
    if (!bone) return null;
    const p = bone.object.getWorldPosition(new THREE.Vector3()).project(this.camera);
    if (p.z > 1) return null;
    return { x: ((p.x + 1) / 2) * this.canvas.clientWidth, y: ((1 - p.y) / 2) * this.canvas.clientHeight };
  }

  // --- the method's picture: the debug volume -------------------------------------------

  /** Reads a job's debug volume (layout in worker/formats/volume.py), checking every count against the
   * bytes it has before making a view of them. Returns {solid}. */
  loadVolume(buffer) {
    this.dropVolume();
    const bytes = new Uint8Array(buffer);
    if (bytes.length < 12 || new TextDecoder().decode(bytes.subarray(0, 8)) !== VOLUME_MAGIC) throw new Error('not a Heatskin volume');
    const length = new DataView(buffer).getUint32(8, true);
    const header = JSON.parse(new TextDecoder().decode(bytes.subarray(12, 12 + length)));
    const [X, Y, Z] = header.shape;
    let at = 12 + length;
    const take = (Type, count) => {
      const size = count * Type.BYTES_PER_ELEMENT;
      if (at % 4 || at + size > buffer.byteLength) throw new Error('the volume is truncated');
      const view = new Type(buffer, at, count);
      at += size + (-size % 4 + 4) % 4;
      return view;
    };
    const mask = take(Uint8Array, Math.ceil((X * Y * Z) / 8));
    const seeds = take(Int16Array, header.solid);
    const indptr = take(Uint32Array, header.solid + 1);
    const bone = take(Uint16Array, header.entries);
    const levels = take(Uint8Array, header.entries);
    // Voxel coordinates of the solid cells, in the C order the file lists them.
    const cells = new Int32Array(header.solid * 3);
    let n = 0;
    for (let c = 0; c < X * Y * Z && n < header.solid; c++) {
      if (!(mask[c >> 3] & (0x80 >> (c & 7)))) continue;
      cells[3 * n] = Math.floor(c / (Y * Z));
      cells[3 * n + 1] = Math.floor(c / Z) % Y;
      cells[3 * n + 2] = c % Z;
      n++;
    }
    if (n !== header.solid) throw new Error('the volume\'s mask and counts disagree');
    const byName = new Map(this.bones.map((b, i) => [b.name, i]));
    // The volume is in the engine's model space, the skinned meshes' own: at rest it sits where
    // their geometry does, under the first mesh's world matrix.
    const group = new THREE.Group();
    group.visible = false;
    group.matrixAutoUpdate = false;
    if (this.meshes[0]) group.matrix.copy(this.meshes[0].matrixWorld);
    this.scene.add(group);
    this.volume = { header, seeds, indptr, bone, levels, cells, group, ours: header.bones.map((name) => byName.get(name) ?? -1) };
    if (this.mode === 'method') this.recolor();
    return { solid: header.solid };
  }

  dropVolume() {
    if (!this.volume) return;
    this.scene.remove(this.volume.group);
    this.volume.group.traverse((o) => { if (o.geometry) o.geometry.dispose(); });
    this.volume = null;
  }

  /** The body as faint points, the selected bone's heat in a slice through its joint, its filament. */
  drawVolume() {
    const { header, seeds, indptr, bone, levels, cells, group, ours } = this.volume;
    group.traverse((o) => { if (o.geometry) o.geometry.dispose(); });
    group.clear();
    const fileBone = ours.indexOf(this.selected);
    const size = header.voxel_size;
    const at = (i, target) => target.set(
      header.origin[0] + (cells[3 * i] + 0.5) * size,
      header.origin[1] + (cells[3 * i + 1] + 0.5) * size,
      header.origin[2] + (cells[3 * i + 2] + 0.5) * size,
    );
    // The slice faces the camera: across the model axis nearest the view direction, through the joint.
    const toModel = group.matrix.clone().invert();
    const joint = this.bones[this.selected]?.object.getWorldPosition(new THREE.Vector3()).applyMatrix4(toModel);
    const view = this.camera.getWorldDirection(new THREE.Vector3()).transformDirection(toModel).toArray().map(Math.abs);
    const axis = view.indexOf(Math.max(...view));
    const sliceAt = joint ? Math.floor((joint.getComponent(axis) - header.origin[axis]) / size) : -1;
    const body = [], slice = [], sliceColors = [], filament = [];
    const p = new THREE.Vector3();
    const color = new THREE.Color();
    for (let i = 0; i < header.solid; i++) {
      at(i, p);
      if (fileBone >= 0 && seeds[i] === fileBone) filament.push(p.x, p.y, p.z);
      let h = 0;
      if (Math.abs(cells[3 * i + axis] - sliceAt) <= SLICE_HALF_VOXELS) {
        for (let e = indptr[i]; e < indptr[i + 1]; e++) if (bone[e] === fileBone) h = levels[e] / HEAT_LEVELS;
      }
      if (h > 0) {  // a voxel this bone's heat never reached stays with the grey body
        heat(h, color);
        slice.push(p.x, p.y, p.z);
        sliceColors.push(color.r, color.g, color.b);
      } else {
        body.push(p.x, p.y, p.z);
      }
    }
    const points = (positions, material, colors) => {
      const geometry = new THREE.BufferGeometry();
      geometry.setAttribute('position', new THREE.Float32BufferAttribute(positions, 3));
      if (colors) geometry.setAttribute('color', new THREE.Float32BufferAttribute(colors, 3));
      group.add(new THREE.Points(geometry, material));
    };
    points(body, new THREE.PointsMaterial({ color: 0x56606c, size: size * BODY_POINT_SHARE, transparent: true, opacity: 0.5 }));
    points(slice, new THREE.PointsMaterial({ size: size * 1.2, vertexColors: true }), sliceColors);
    const glow = new THREE.PointsMaterial({ color: HIGHLIGHT, size: size * 2, depthTest: false, transparent: true });
    points(filament, glow);
    group.children.at(-1).renderOrder = 11;
    return { body: body.length / 3, slice: slice.length / 3, filament: filament.length / 3 };
  }

  // --- posing -------------------------------------------------------------------------------

  stopPose() {
    if (this.mixer) this.mixer.stopAllAction();
    for (const b of this.bones) {
      b.object.quaternion.copy(b.rest);
      b.object.position.copy(b.restPosition);
      b.object.scale.copy(b.restScale);
    }
    this.bindPosed = false;
    this.root?.updateMatrixWorld(true);
  }

  position(i) { return this.bones[i].object.getWorldPosition(new THREE.Vector3()); }

  /** Where a bone points, in world space: to its children's mean, or (a leaf) along its own +Y as glTF rigs do. */
  direction(i) {
    const bone = this.bones[i];
    if (!bone.children.length) return new THREE.Vector3(0, 1, 0).transformDirection(bone.object.matrixWorld);
    const mean = new THREE.Vector3();
    for (const c of bone.children) mean.add(this.position(c));
    return mean.divideScalar(bone.children.length).sub(this.position(i)).normalize();
  }

  /** Turns bone `i` by `radians` about a world-space `axis` through its joint, on top of its current pose. */
  rotateWorld(i, axis, radians) {
    const object = this.bones[i].object;
    object.updateWorldMatrix(true, false);
    const parent = object.parent.getWorldQuaternion(new THREE.Quaternion());
    const turn = new THREE.Quaternion().setFromAxisAngle(axis, radians);
    const world = parent.clone().multiply(object.quaternion);
    object.quaternion.copy(parent.invert().multiply(turn.multiply(world)));
    object.updateMatrixWorld(true);
  }

  /** The pose test: the selected bone bent about its joint. `axis`: 'across' turns it within the screen
   * plane (the bend a viewer sees), 'toward' toward the camera, 'twist' about the bone itself. */
  bend(degrees, axis = 'across') {
    this.stopPose();
    if (this.selected < 0) return;
    const along = this.direction(this.selected);
    const view = this.camera.getWorldDirection(new THREE.Vector3());
    const across = new THREE.Vector3().crossVectors(along, view);
    if (across.lengthSq() < 1e-8) across.set(1, 0, 0);  // a bone pointing at the camera: any bend is sideways
    across.normalize();
    const turn = { across, toward: new THREE.Vector3().crossVectors(along, across).normalize(), twist: along }[axis];
    this.rotateWorld(this.selected, turn, THREE.MathUtils.degToRad(degrees));
    this.refreshBounds();
  }

  refreshBounds() { for (const mesh of this.meshes) mesh.computeBoundingSphere(); }

  /** Limbs found from the hierarchy and the rest directions, not names: the spine climbs from the root
   * bone with the most descendants toward the highest branch; limbs hanging off it below LEG_ZONE of the
   * height and pointing down are legs, the others that are not pointing up are arms. Each limb keeps its
   * long bones (upper and lower). */
  findLimbs() {
    const up = new THREE.Vector3(0, 1, 0);  // glTF is +Y up, +Z forward
    const n = this.bones.length;
    const pos = this.bones.map((_, i) => this.position(i));
    const below = (i) => [i, ...this.bones[i].children.flatMap(below)];
    const roots = this.bones.map((b, i) => i).filter((i) => this.bones[i].parent < 0);
    if (!n || !roots.length) return { arms: [], legs: [], spine: [], up, forward: new THREE.Vector3(0, 0, 1) };
    const root = roots.reduce((a, b) => (below(b).length > below(a).length ? b : a));
    const highest = (i) => Math.max(...below(i).map((j) => pos[j].y));
    const spine = [root];
    for (;;) {
      const kids = this.bones[spine.at(-1)].children;
      if (!kids.length) break;
      const next = kids.reduce((a, b) => (highest(b) > highest(a) ? b : a));
      if (highest(next) <= pos[spine.at(-1)].y) break;
      spine.push(next);
    }
    const low = Math.min(...pos.map((p) => p.y)), high = Math.max(...pos.map((p) => p.y));
    const chain = (i) => {
      const out = [i];
      while (this.bones[out.at(-1)].children.length) {
        const kids = this.bones[out.at(-1)].children;
        out.push(kids.reduce((a, b) => (below(b).length > below(a).length ? b : a)));
      }
      return out;
    };
    const arms = [], legs = [];
    for (const s of spine) {
      for (const c of this.bones[s].children) {
        if (spine.includes(c)) continue;
        const bones = chain(c);
        const reach = pos[bones.at(-1)].clone().sub(pos[s]);
        const length = bones.slice(1).reduce((sum, b, k) => sum + pos[b].distanceTo(pos[bones[k]]), 0);
        if (reach.lengthSq() === 0 || length === 0) continue;
        // The upper bone is the first long one; the lower the one after it, which may be a leaf at the
        // knee (IK rigs put the foot elsewhere), so its own length is not asked for.
        const upper = bones.findIndex((b, k) => k + 1 < bones.length && pos[b].distanceTo(pos[bones[k + 1]]) >= LIMB_SEGMENT_SHARE * length);
        if (upper < 0 || upper + 1 >= bones.length) continue;
        const limb = { upper: bones[upper], lower: bones[upper + 1] };
        const lowSide = pos[s].y < low + LEG_ZONE * (high - low);
        const down = -reach.y / reach.length();
        if (down > STEEP_LEG || (lowSide && down > 0.5)) legs.push(limb);
        else if (reach.y < 0.7 * reach.length()) arms.push(limb);
      }
    }
    // Forward: a quadruped's head lies ahead of its root; a biped's above it, and glTF faces +Z.
    const ahead = pos[spine.at(-1)].clone().sub(pos[root]).setY(0);
    const forward = ahead.length() > 0.25 * (high - low) ? ahead.normalize() : new THREE.Vector3(0, 0, 1);
    return { arms, legs, spine, up, forward };
  }

  /** A stock test pose: 'arms-up', 'squat' or 'twist' (forearms and spine turned about themselves),
   * or 'rest'. Returns how many limbs it moved. */
  pose(name) {
    this.stopPose();
    const { arms, legs, spine, up, forward } = this.rig;
    let moved = 0;
    if (name === 'arms-up') {
      for (const arm of arms) {
        const d = this.direction(arm.upper);
        const axis = new THREE.Vector3().crossVectors(d, up);
        if (axis.lengthSq() < 1e-8) continue;
        this.rotateWorld(arm.upper, axis.normalize(), ARM_RAISE_SHARE * d.angleTo(up));
        moved++;
      }
    } else if (name === 'squat') {
      for (const leg of legs) {
        const axis = new THREE.Vector3().crossVectors(this.direction(leg.upper), forward);
        if (axis.lengthSq() < 1e-8) continue;
        axis.normalize();
        this.rotateWorld(leg.upper, axis, SQUAT_THIGH_RAD);
        this.rotateWorld(leg.lower, axis, -SQUAT_KNEE_RAD);
        moved++;
      }
    } else if (name === 'twist') {
      for (const arm of arms) { this.rotateWorld(arm.lower, this.direction(arm.lower), TWIST_FOREARM_RAD); moved++; }
      const turning = spine.slice(1);
      // About each spine bone's own direction: the vertical for a biped, along the body for a quadruped.
      for (const s of turning) this.rotateWorld(s, this.direction(s), TWIST_SPINE_RAD / turning.length);
      moved += turning.length ? 1 : 0;
    }
    this.refreshBounds();
    return moved;
  }

  play(name) {
    this.stopPose();
    const clip = this.animations.find((a) => (a.name || 'animation') === name);
    if (clip) this.mixer.clipAction(clip).play();
  }

  // --- picking ------------------------------------------------------------------------------

  hit(clientX, clientY) {
    const rect = this.canvas.getBoundingClientRect();
    const pointer = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(pointer, this.camera);
    return ray.intersectObjects(this.meshes, false)[0] || null;
  }

  /** The vertex under the cursor (the hit triangle's corner nearest the hit) and its bones, heaviest
   * first: [{bone, name, weight}], or null off the model. */
  weightsAt(clientX, clientY) {
    const hit = this.hit(clientX, clientY);
    if (!hit) return null;
    const corners = [hit.face.a, hit.face.b, hit.face.c];
    const b = hit.barycoord;
    const vertex = b ? corners[[b.x, b.y, b.z].indexOf(Math.max(b.x, b.y, b.z))] : corners[0];
    const { joint, weight } = this.weightsOf(hit.object);
    const bones = [];
    for (let k = vertex * INFLUENCES; k < (vertex + 1) * INFLUENCES; k++) {
      if (joint[k] >= 0) bones.push({ bone: joint[k], name: this.bones[joint[k]].name, weight: weight[k] });
    }
    bones.sort((x, y) => y.weight - x.weight);
    const diff = this.comparison?.diffs.get(hit.object);
    return { vertex, bones, difference: diff ? diff[vertex] : null };
  }

  pick(clientX, clientY) {
    const at = this.weightsAt(clientX, clientY);
    return at && at.bones.length ? at.bones[0].bone : -1;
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
