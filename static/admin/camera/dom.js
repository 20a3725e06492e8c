// The camera page's DOM helpers, shared by its modules (static/admin/camera.js and
// static/admin/camera/*.js): element by id, SVG elements, emptying a node, number format.
export const SVG_NS = "http://www.w3.org/2000/svg";
export const el = (id) => document.getElementById(id);

export function svgEl(tag, attrs, parent) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

export function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
}

export const fmt = (v, digits) => (v === null || v === undefined || !Number.isFinite(v) ? "—" : v.toFixed(digits));
