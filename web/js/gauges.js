// Distance gauges (HTML): 0..scale with the risk mark; NO DATA when the reading is null.
// PSM2 is the left instrument (gauge top-left), PSM1 the right one (gauge top-right).

const SVG = "http://www.w3.org/2000/svg";

export class Gauge {
  /**
   * @param {HTMLElement} root
   * @param {{label: string, variant?: "bar"|"dial", scaleMm?: number, riskMm?: number, warnMm?: number, dangerMm?: number,
   *          imageShowsValue?: boolean}} opts
   * "bar": a horizontal bar (operator console); "dial": a semicircular dial like the one burnt into the overlay
   * (surgeon view, laid exactly over it).
   * `imageShowsValue`: the image under the gauge already shows the value (the surgeon view's dial lies over the
   * dial the pipeline burnt into the very frame on screen). A known value then hides this gauge, so the image's
   * own dial shows through, always in step with the image; the gauge appears only to show NO DATA over it. It
   * touches the DOM only when it changes between the two, not with every value: each DOM change costs the
   * browser a style, layout and paint pass, which at frame rate was the surgeon view's largest cost.
   */
  constructor(root, { label, variant = "bar", scaleMm = 60, riskMm = 30, warnMm = 10, dangerMm = 5, imageShowsValue = false }) {
    this.root = root;
    this.variant = variant;
    this.imageShowsValue = imageShowsValue;
    this.scaleMm = scaleMm;
    this.riskMm = riskMm;
    this.warnMm = warnMm;
    this.dangerMm = dangerMm;
    root.classList.add("gauge", `gauge--${variant}`);
    this.last = {};
    this.value = null;
    if (variant === "dial") {
      this.buildDial(label);
      this.show(null, "no frame yet");
      return;
    }
    root.innerHTML = `
      <div class="gauge-head"><span class="gauge-label"></span><span class="gauge-uncal" title="no hand-eye / hand-hand calibration: identity in use">UNCALIBRATED</span><span class="gauge-value"></span></div>
      <div class="gauge-bar">
        <div class="gauge-fill"></div>
        <div class="gauge-risk" title="risk area"></div>
        <div class="gauge-nodata">NO DATA</div>
      </div>
      <div class="gauge-scale"><span>0</span><span class="gauge-risk-label"></span><span class="gauge-max"></span></div>`;
    root.querySelector(".gauge-label").textContent = label;
    this.valueEl = root.querySelector(".gauge-value");
    this.fillEl = root.querySelector(".gauge-fill");
    const riskEl = root.querySelector(".gauge-risk");
    riskEl.style.left = `${(100 * riskMm) / scaleMm}%`;
    const riskLabel = root.querySelector(".gauge-risk-label");
    riskLabel.textContent = `${(riskMm / 10).toFixed(0)} cm`;
    riskLabel.style.left = `${(100 * riskMm) / scaleMm}%`;
    root.querySelector(".gauge-max").textContent = `${(scaleMm / 10).toFixed(0)} cm`;
    this.show(null, "no frame yet");
  }

  buildDial(label) {
    // viewBox 200 x 150: centre (100, 112), radius 78; value 0 at the left end, scale at the right end.
    const cx = 100;
    const cy = 112;
    const r = 78;
    const at = (mm, rad = r) => {
      const t = Math.PI * (1 - Math.max(0, Math.min(1, mm / this.scaleMm)));
      return [cx + rad * Math.cos(t), cy - rad * Math.sin(t)];
    };
    const arc = (a, b, cls) => {
      const [x0, y0] = at(a);
      const [x1, y1] = at(b);
      return `<path class="${cls}" d="M ${x0.toFixed(1)} ${y0.toFixed(1)} A ${r} ${r} 0 0 1 ${x1.toFixed(1)} ${y1.toFixed(1)}"/>`;
    };
    const [rx0, ry0] = at(this.riskMm, r - 12);
    const [rx1, ry1] = at(this.riskMm, r + 12);
    this.root.innerHTML = `
      <svg viewBox="0 0 200 150" xmlns="${SVG}" role="img">
        <rect class="dial-bg" x="1" y="1" width="198" height="148" rx="10"/>
        <text class="dial-label" x="10" y="20">${label}</text>
        ${arc(0, this.scaleMm, "band band-safe")}
        ${arc(0, this.riskMm, "band band-risk")}
        ${arc(0, this.warnMm, "band band-warn")}
        ${arc(0, this.dangerMm, "band band-danger")}
        <line class="dial-risk" x1="${rx0.toFixed(1)}" y1="${ry0.toFixed(1)}" x2="${rx1.toFixed(1)}" y2="${ry1.toFixed(1)}"/>
        <text class="dial-tick" x="${cx - r}" y="${cy + 17}" text-anchor="middle">0</text>
        <text class="dial-tick" x="${cx + r - 4}" y="${cy + 17}" text-anchor="middle">${(this.scaleMm / 10).toFixed(0)}</text>
        <line class="dial-needle" x1="${cx}" y1="${cy}" x2="${cx}" y2="${cy - r + 6}"/>
        <circle class="dial-hub" cx="${cx}" cy="${cy}" r="5"/>
        <g class="dial-cross"><line x1="30" y1="40" x2="170" y2="125"/><line x1="170" y1="40" x2="30" y2="125"/></g>
        <text class="gauge-value dial-value" x="${cx}" y="${cy + 30}" text-anchor="middle"></text>
        <text class="dial-uncal" x="190" y="20" text-anchor="end">UNCALIBRATED</text>
      </svg>`;
    this.valueEl = this.root.querySelector(".dial-value");
    this.needleEl = this.root.querySelector(".dial-needle");
    this.fillEl = null;
    this.dialCentre = [cx, cy];
  }

  /**
   * Show a distance (mm) or, for null, NO DATA with the reason as tooltip. `uncalibrated`: the distance rests
   * on a missing calibration part, so the gauge carries an UNCALIBRATED tag (with a value or with NO DATA).
   */
  show(mm, reason = null, uncalibrated = false) {
    if (!!uncalibrated !== this.last.uncalibrated) this.root.classList.toggle("uncalibrated", !!uncalibrated);
    const known = mm !== null && mm !== undefined && Number.isFinite(mm);
    const state = known ? this.level(mm) : "nodata";
    const frac = known ? Math.max(0, Math.min(1, mm / this.scaleMm)) : 0;
    const width = frac.toFixed(3); // the bar's fill fraction (1/1000 of the scale: below a pixel)
    const text = !known ? "NO DATA" : mm > this.scaleMm ? `> ${(this.scaleMm / 10).toFixed(1)} cm` : `${(mm / 10).toFixed(1)} cm`;
    const title = known ? "" : `NO DATA: ${reason || "unknown"}`;
    this.value = known ? mm : null;
    if (this.imageShowsValue) {
      const shown = known ? "image" : "nodata";
      if (shown !== this.last.state) {
        this.root.classList.toggle("nodata", !known);
        this.root.classList.toggle("from-image", known);
        this.root.dataset.state = shown;
        this.valueEl.textContent = known ? "" : "NO DATA";
      }
      if (title !== this.last.title) this.root.title = title;
      this.last = { state: shown, title, uncalibrated: !!uncalibrated };
      return;
    }
    // Touch the DOM only for what changed (this runs with every video frame).
    if (state !== this.last.state) {
      this.root.classList.toggle("nodata", !known);
      this.root.dataset.state = state;
    }
    if (width !== this.last.width) {
      if (this.fillEl) this.fillEl.style.transform = `scaleX(${width})`;
      if (this.needleEl) {
        const deg = known ? 180 * frac - 90 : 0;
        this.needleEl.setAttribute("transform", `rotate(${deg.toFixed(1)} ${this.dialCentre[0]} ${this.dialCentre[1]})`);
      }
    }
    if (text !== this.last.text) this.valueEl.textContent = text;
    if (title !== this.last.title) this.root.title = title;
    this.last = { state, width, text, title, uncalibrated: !!uncalibrated, ttc: this.last.ttc };
  }

  /**
   * The contact line (issue 20): `contact` is the telemetry's {level, ttc_s} for this instrument, or null for
   * NO DATA. Bar gauges only (the surgeon view's dial lies over the image, which carries the same line).
   */
  showContact(contact) {
    if (this.variant !== "bar") return;
    if (!this.ttcEl) {
      this.ttcEl = document.createElement("div");
      this.ttcEl.className = "gauge-ttc";
      this.root.appendChild(this.ttcEl);
    }
    const level = contact && contact.level ? contact.level : "no_data";
    const ttc = contact && Number.isFinite(contact.ttc_s) ? `${contact.ttc_s.toFixed(1)} s` : "–";
    const text = level === "no_data" ? "TTC NO DATA" : level === "warning" ? `WARNING · TTC ${ttc}` : `TTC ${ttc}`;
    if (text !== this.last.ttc) {
      this.ttcEl.textContent = text;
      this.ttcEl.dataset.level = level;
      this.root.classList.toggle("contact-warning", level === "warning");
      this.last.ttc = text;
    }
  }

  level(mm) {
    if (mm < this.dangerMm) return "danger";
    if (mm < this.warnMm) return "warn";
    if (mm < this.riskMm) return "risk";
    return "safe";
  }
}
