// The 3D view's screen-sized sprites: canvas textures, text labels, and their placement each
// frame (issue 15 §3). Used by static/admin/scene.js and static/admin/scene/*.js.
import * as THREE from "three";

export function canvasTexture(draw, width, height) {
  const c = document.createElement("canvas");
  c.width = width;
  c.height = height;
  draw(c.getContext("2d"), width, height);
  const texture = new THREE.CanvasTexture(c);
  texture.colorSpace = THREE.SRGBColorSpace;
  return texture;
}

export function textSprite(text, color) {
  const font = "600 26px system-ui, sans-serif";
  const probe = document.createElement("canvas").getContext("2d");
  probe.font = font;
  const width = Math.ceil(probe.measureText(text).width) + 20;
  const texture = canvasTexture((ctx, w, h) => {
    ctx.fillStyle = "rgba(16, 22, 30, 0.78)";
    ctx.beginPath();
    ctx.roundRect(0, 0, w, h, 8);
    ctx.fill();
    ctx.font = font;
    ctx.fillStyle = color;
    ctx.textBaseline = "middle";
    ctx.fillText(text, 10, h / 2 + 1);
  }, width, 38);
  const sprite = new THREE.Sprite(
    new THREE.SpriteMaterial({ map: texture, sizeAttenuation: false, depthTest: false, transparent: true })
  );
  const height = 0.032;
  sprite.scale.set((height * width) / 38, height, 1);
  sprite.center.set(0, -0.3);
  sprite.renderOrder = 30;
  return sprite;
}

export function markLabel(sprite, rank) {
  sprite.userData.label = true;
  sprite.userData.rank = rank;
  sprite.userData.center = sprite.center.clone();
  return sprite;
}

// Labels (asset names, camera names, pins) are screen-sized sprites: near an edge one flips
// to the side that keeps it on screen, and one that would cover a label already placed is
// hidden for this frame (asset labels first, then cameras, then pins) — issue 15 §3.
export function declutterLabels(scene, view, size, root) {
  const vw = size.x, vh = size.y;
  if (!vw || !vh) return;
  const perUnit = vh / (2 * Math.tan(THREE.MathUtils.degToRad(view.fov) / 2)); // px per sprite unit
  const placed = [];
  const labels = [];
  scene.traverse((o) => {
    if (o.isSprite && o.userData.label) labels.push(o);
  });
  labels.sort((a, b) => a.userData.rank - b.userData.rank);
  const p = new THREE.Vector3();
  let hidden = 0;
  for (const sprite of labels) {
    sprite.material.visible = true;
    if (!sprite.parent || !isShown(sprite)) continue;
    sprite.getWorldPosition(p).project(view);
    if (p.z > 1 || p.z < -1) continue;
    const x = (p.x + 1) / 2 * vw, y = (1 - p.y) / 2 * vh;
    const w = sprite.scale.x * perUnit, h = sprite.scale.y * perUnit;
    const base = sprite.userData.center;
    sprite.center.set(x + w * (1 - base.x) > vw - 2 ? 1 : base.x, y - h * (1 - base.y) < 2 ? 1.3 : base.y);
    const left = x - w * sprite.center.x, top = y - h * (1 - sprite.center.y);
    const box = [left, top, left + w, top + h];
    if (placed.some((b) => box[0] < b[2] && box[2] > b[0] && box[1] < b[3] && box[3] > b[1])) {
      sprite.material.visible = false;
      hidden += 1;
      continue;
    }
    placed.push(box);
  }
  root.dataset.labelsHidden = String(hidden);
}

function isShown(o) {
  for (let n = o; n; n = n.parent) if (!n.visible) return false;
  return true;
}
