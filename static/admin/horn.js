// The horn (issue 5 §5), on every signed-in page: a WebAudio chime repeated while an alarm
// waits for an operator (the banner's count: unacknowledged, neither shelved nor suppressed),
// until it is acknowledged or shelved, or the person mutes it (remembered in this browser and
// shared between its tabs). State on <body data-horn="silent|sounding|muted|blocked|unavailable">.
(function () {
  "use strict";
  const $ = (sel, root) => (root || document).querySelector(sel);

  // A WebAudio two-tone chime, repeated while an alarm waits for an operator (the banner's
  // count: unacknowledged, neither shelved nor suppressed) unless muted in this browser.

  const MUTE_KEY = "avreg.horn.muted";
  const HORN_PERIOD_MS = 4000;

  const Horn = {
    count: 0,
    muted: false,
    ctx: null,
    timer: null,
    beeps: 0,

    init(count) {
      this.muted = localStorage.getItem(MUTE_KEY) === "1";
      $("#horn-mute").addEventListener("click", () => this.setMuted(!this.muted));
      $("#horn-enable").addEventListener("click", () => this.unlock());
      // Browsers keep audio suspended until the person interacts with the page.
      for (const type of ["pointerdown", "keydown"]) {
        document.addEventListener(type, () => this.unlock(), { capture: true });
      }
      window.addEventListener("storage", (e) => {
        if (e.key === MUTE_KEY) {
          this.muted = e.newValue === "1";
          this.update();
        }
      });
      document.addEventListener("avreg:unacknowledged", (e) => this.set(e.detail.count));
      this.set(count);
    },

    set(count) {
      this.count = Number(count) || 0;
      this.update();
    },

    setMuted(muted) {
      this.muted = muted;
      localStorage.setItem(MUTE_KEY, muted ? "1" : "0");
      if (!muted) this.unlock();
      this.update();
    },

    context() {
      if (this.ctx) return this.ctx;
      const Ctx = window.AudioContext || window.webkitAudioContext;
      if (!Ctx) return null;
      try {
        this.ctx = new Ctx();
      } catch (_) {
        return null;
      }
      this.ctx.addEventListener("statechange", () => this.update());
      return this.ctx;
    },

    unlock() {
      if (this.ctx && this.ctx.state === "running") return;
      const ctx = this.context();
      if (ctx) ctx.resume().then(() => this.update(), () => {});
    },

    state() {
      if (this.count <= 0) return "silent";
      if (this.muted) return "muted";
      const ctx = this.context();
      if (!ctx) return "unavailable";
      if (ctx.state === "running") return "sounding";
      ctx.resume().then(() => this.update(), () => {}); // allowed once there was a gesture
      return "blocked";
    },

    update() {
      const state = this.state();
      if (state === "sounding") {
        if (!this.timer) {
          this.beep();
          this.timer = setInterval(() => this.beep(), HORN_PERIOD_MS);
        }
      } else if (this.timer) {
        clearInterval(this.timer);
        this.timer = null;
      }
      document.body.dataset.horn = state;
      const label = {
        silent: "no alarm waiting",
        sounding: "sounding",
        muted: "muted",
        blocked: "sound blocked by the browser",
        unavailable: "no audio in this browser",
      }[state];
      $("#horn-state").textContent = label;
      $("#horn").className = "horn " + state;
      const mute = $("#horn-mute");
      mute.textContent = this.muted ? "Unmute sound" : "Mute sound";
      mute.setAttribute("aria-pressed", String(this.muted));
      $("#horn-enable").hidden = state !== "blocked";
    },

    beep() {
      const ctx = this.ctx;
      if (!ctx || ctx.state !== "running") return;
      const t0 = ctx.currentTime + 0.01;
      [880, 660].forEach((freq, i) => {
        const start = t0 + i * 0.28;
        const osc = ctx.createOscillator();
        const gain = ctx.createGain();
        osc.type = "triangle";
        osc.frequency.value = freq;
        gain.gain.setValueAtTime(0.0001, start);
        gain.gain.exponentialRampToValueAtTime(0.2, start + 0.02);
        gain.gain.exponentialRampToValueAtTime(0.0001, start + 0.25);
        osc.connect(gain).connect(ctx.destination);
        osc.start(start);
        osc.stop(start + 0.26);
      });
      this.beeps += 1;
      document.body.dataset.hornBeeps = String(this.beeps);
    },
  };

  document.addEventListener("DOMContentLoaded", () => {
    const banner = $("#alarm-banner");
    if (!banner || !$("#horn")) return;
    Horn.init(Number(banner.dataset.count || 0));
  });
})();
