// Keypoint labels on the camera page's photo, decluttered (issue 15 §3).
import { svgEl } from "./dom.js";

// Labels that would overlap another label or a keypoint's ring (issue 15 §3: "CC6" over
// "BB6") move to the first free spot of eight around their point, with a leader line when
// moved away; a label with no free spot is hidden (the point's <title> still names it).
// The selected point's label is placed first, so it always shows.
const LABEL_SPOTS = [[1, -1], [1, 1], [-1, -1], [-1, 1], [1, 0], [-1, 0], [0, -1.6], [0, 1.6]];
export function declutterLabels(layer, k, selected, cam) {
  const groups = [...layer.querySelectorAll("g.kp")];
  groups.sort((a, b) => (b.dataset.name === selected) - (a.dataset.name === selected));
  const taken = groups.map((g) => {
    const x = Number(g.dataset.x), y = Number(g.dataset.y), r = 7 * k;
    return { x0: x - r, y0: y - r, x1: x + r, y1: y + r };
  });
  const hits = (b) => taken.some((t) => b.x0 < t.x1 && b.x1 > t.x0 && b.y0 < t.y1 && b.y1 > t.y0);
  for (const g of groups) {
    const text = g.querySelector("text");
    if (!text) continue;
    const px = Number(g.dataset.x), py = Number(g.dataset.y);
    const w = text.getComputedTextLength ? text.getComputedTextLength() : g.dataset.name.length * 8 * k;
    const h = 13 * k;
    let placed = null;
    for (const [sx, sy] of LABEL_SPOTS) {
      const ax = sx > 0 ? 9 * k : sx < 0 ? -9 * k - w : -w / 2;
      const ay = sy < 0 ? -9 * k * Math.abs(sy) : sy > 0 ? 9 * k * Math.abs(sy) + h * 0.8 : h * 0.35;
      const box = { x0: px + ax - 1 * k, y0: py + ay - h * 0.85, x1: px + ax + w + 1 * k, y1: py + ay + h * 0.2 };
      if (box.x0 < 0 || box.x1 > cam.width || box.y0 < 0 || box.y1 > cam.height) continue;
      if (!hits(box)) {
        placed = { ax, ay, box, moved: !(sx === 1 && sy === -1) };
        break;
      }
    }
    if (!placed) {
      text.remove();
      g.classList.add("label-hidden");
      continue;
    }
    text.setAttribute("x", placed.ax);
    text.setAttribute("y", placed.ay);
    taken.push(placed.box);
    if (placed.moved) {
      g.classList.add("label-moved");
      // The leader: from the ring towards the label's nearer edge.
      const lx = placed.ax < 0 ? placed.ax + w : placed.ax, ly = placed.ay - h * 0.35;
      const len = Math.hypot(lx, ly) || 1;
      const line = svgEl("line", {
        class: "leader", x1: (lx / len) * 7 * k, y1: (ly / len) * 7 * k, x2: lx, y2: ly, "stroke-width": k,
      });
      g.insertBefore(line, text);
    }
  }
}
