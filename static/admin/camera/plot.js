// The camera page's d_pnp(f) plot (paper 001 Fig. 14): GET /cameras/{id}/focal-scan over the
// registration's range — over the keypoints that registration kept unless "all keypoints"
// is ticked — drawn as an SVG curve with Algorithm 1's evaluations and the chosen f.
import { clear, el, fmt, svgEl } from "./dom.js";

const avreg = window.avreg;
const PLOT_POINTS = 120;


function niceTicks(lo, hi, count) {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

export async function plot(cam, range, reg) {
  const status = el("plot-status");
  const chart = el("focal-plot");
  status.textContent = "computing…";
  let scan;
  try {
    const q = new URLSearchParams({ f_min: range.f_min, f_max: range.f_max, n: PLOT_POINTS });
    // Over what the registration kept (issue 15 §3): with its outliers in, the curve's
    // minimum is not the registration's d_pnp; the checkbox puts them back.
    if (reg && !el("plot-all-keypoints").checked) q.set("registration_id", reg.id);
    scan = await avreg.api("GET", `cameras/${cam.id}/focal-scan?${q}`);
  } catch (error) {
    chart.hidden = true;
    status.textContent = "";
    const p = Object.assign(document.createElement("span"), { className: "error", textContent: error.message });
    p.dataset.field = ((error.problem && error.problem.errors) || [{ field: "form" }])[0].field;
    status.appendChild(p);
    throw error;
  }
  drawPlot(scan, reg);
  const which = scan.registration_id
    ? `the ${scan.n_keypoints} keypoints registration #${scan.registration_id} kept` +
      (scan.excluded_keypoints.length ? ` (${scan.excluded_keypoints.join(", ")} rejected, left out)` : "")
    : `all ${scan.n_keypoints} saved keypoints`;
  status.textContent = `${scan.n} focal scales over [${scan.f_min}, ${scan.f_max}], ${which}; lowest d_pnp ${fmt(scan.best.d_pnp, 2)} px at f = ${scan.best.focal_length_scale.toFixed(3)}`;
  status.dataset.registrationId = scan.registration_id ? String(scan.registration_id) : "";
  return scan;
}

function drawPlot(scan, reg) {
  const chart = el("focal-plot");
  clear(chart);
  chart.hidden = false;
  const W = 640, H = 280, L = 58, R = 16, T = 14, B = 40;
  const pts = scan.points.filter((p) => p.d_pnp !== null && Number.isFinite(p.d_pnp));
  const ds = pts.map((p) => p.d_pnp);
  const dMin = Math.min(...ds), dMax = Math.max(...ds);
  // Fig. 14's values span orders of magnitude: a log axis when they do, so the valley shows.
  const log = dMax / Math.max(dMin, 1e-9) > 30 && dMin > 0;
  const yOf = log
    ? (() => {
      const a = Math.log10(Math.max(dMin, 1e-3)), b = Math.log10(dMax);
      return (d) => T + (H - T - B) * (1 - (Math.log10(Math.max(d, 1e-3)) - a) / (b - a || 1));
    })()
    : (d) => T + (H - T - B) * (1 - d / (dMax || 1));
  const xOf = (f) => L + (W - L - R) * ((f - scan.f_min) / (scan.f_max - scan.f_min));
  chart.dataset.scale = log ? "log" : "linear";
  chart.dataset.fMin = String(scan.f_min);
  chart.dataset.fMax = String(scan.f_max);

  const axes = svgEl("g", { class: "axes" }, chart);
  svgEl("line", { x1: L, y1: H - B, x2: W - R, y2: H - B }, axes);
  svgEl("line", { x1: L, y1: T, x2: L, y2: H - B }, axes);
  for (const f of niceTicks(scan.f_min, scan.f_max, 8)) {
    const x = xOf(f);
    svgEl("line", { x1: x, y1: H - B, x2: x, y2: H - B + 4 }, axes);
    svgEl("line", { x1: x, y1: T, x2: x, y2: H - B, class: "grid" }, axes);
    const t = svgEl("text", { x, y: H - B + 16, "text-anchor": "middle" }, axes);
    t.textContent = String(f);
  }
  const yTicks = log
    ? (() => {
      const out = [];
      for (let e = Math.floor(Math.log10(Math.max(dMin, 1e-3))); e <= Math.ceil(Math.log10(dMax)); e++) {
        for (const m of [1, 2, 5]) {
          const v = m * 10 ** e;
          if (v >= dMin * 0.999 && v <= dMax * 1.001) out.push(v);
        }
      }
      return out;
    })()
    : niceTicks(0, dMax, 5);
  for (const d of yTicks) {
    const y = yOf(d);
    svgEl("line", { x1: L - 4, y1: y, x2: L, y2: y }, axes);
    svgEl("line", { x1: L, y1: y, x2: W - R, y2: y, class: "grid" }, axes);
    const t = svgEl("text", { x: L - 7, y: y + 4, "text-anchor": "end" }, axes);
    t.textContent = d >= 100 ? d.toFixed(0) : String(Number(d.toPrecision(3)));
  }
  const xl = svgEl("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle", class: "label" }, axes);
  xl.textContent = "focal length scale f = fx / image height";
  const yl = svgEl("text", { x: 14, y: (T + H - B) / 2, "text-anchor": "middle", class: "label", transform: `rotate(-90 14 ${(T + H - B) / 2})` }, axes);
  yl.textContent = log ? "d_pnp (px, log scale)" : "d_pnp (px)";

  const d = pts.map((p, i) => `${i ? "L" : "M"}${xOf(p.focal_length_scale).toFixed(2)} ${yOf(p.d_pnp).toFixed(2)}`).join(" ");
  svgEl("path", { id: "focal-curve", d, class: "curve", "data-points": String(pts.length) }, chart);

  // The evaluations the calibration made (Algorithm 1's f2, f3 pairs; auto's iterates).
  if (reg && reg.search_trace) {
    const trace = svgEl("g", { class: "trace" }, chart);
    for (const [f, dp] of reg.search_trace) {
      if (f < scan.f_min || f > scan.f_max || !Number.isFinite(dp)) continue;
      svgEl("circle", { cx: xOf(f), cy: yOf(Math.min(Math.max(dp, dMin), dMax)), r: 2.5 }, trace);
    }
  }
  if (reg) {
    const f = reg.focal_length_scale;
    const g = svgEl("g", { id: "focal-chosen", class: "chosen", "data-f": String(f) }, chart);
    const inside = f >= scan.f_min && f <= scan.f_max;
    const x = xOf(Math.min(Math.max(f, scan.f_min), scan.f_max));
    g.dataset.x = String(x);
    svgEl("line", { x1: x, y1: T, x2: x, y2: H - B }, g);
    const label = svgEl("text", { x: x + (x > W - 140 ? -6 : 6), y: T + 12, "text-anchor": x > W - 140 ? "end" : "start" }, g);
    label.textContent = `f = ${f.toFixed(3)}, d_pnp = ${reg.d_pnp.toFixed(2)} px${inside ? "" : " (outside the plotted range)"}`;
  }
}
