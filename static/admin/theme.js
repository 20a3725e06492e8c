// The colour theme (issue 15 §1): light, dark, or the system's (prefers-color-scheme) when
// the operator never chose. Loaded in <head> without `defer`, so the page is painted in the
// remembered theme from the first frame; the header's toggle switches and remembers it.
// The palette itself is CSS variables in admin.css (`:root` and `[data-theme=dark]`).
(function () {
  "use strict";
  const KEY = "avreg-theme";
  const root = document.documentElement;
  const stored = () => {
    try { return localStorage.getItem(KEY); } catch (_) { return null; }
  };
  const system = () => (window.matchMedia && matchMedia("(prefers-color-scheme: dark)").matches ? "dark" : "light");
  const apply = (theme) => {
    root.dataset.theme = theme;
    const button = document.getElementById("theme-toggle");
    if (button) {
      button.setAttribute("aria-pressed", theme === "dark" ? "true" : "false");
      button.textContent = theme === "dark" ? "☀ Light" : "☾ Dark";
      button.title = `switch to the ${theme === "dark" ? "light" : "dark"} theme (remembered in this browser)`;
    }
  };
  const chosen = stored();
  apply(chosen === "dark" || chosen === "light" ? chosen : system());
  if (window.matchMedia) {
    matchMedia("(prefers-color-scheme: dark)").addEventListener("change", () => {
      if (!stored()) apply(system());
    });
  }
  document.addEventListener("DOMContentLoaded", () => {
    apply(root.dataset.theme);
    const button = document.getElementById("theme-toggle");
    if (!button) return;
    button.addEventListener("click", () => {
      const next = root.dataset.theme === "dark" ? "light" : "dark";
      try { localStorage.setItem(KEY, next); } catch (_) { /* private mode: not remembered */ }
      apply(next);
      document.dispatchEvent(new CustomEvent("avreg:theme", { detail: { theme: next } }));
    });
  });
})();
