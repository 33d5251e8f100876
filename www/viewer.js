// A small orthographic mesh viewer on canvas 2D: flat-shaded triangles, back faces culled,
// painter's order; drag to turn, double-click to face the front. No WebGL needed, so it works
// wherever the page does.

export class MeshViewer {
  /** @param {HTMLCanvasElement} canvas */
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.yaw = 0;
    this.pitch = 0;
    this.vertices = null;
    this.faces = null;
    this.pending = false;
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, yaw: this.yaw, pitch: this.pitch };
      canvas.setPointerCapture(e.pointerId);
      canvas.classList.add("dragging");
    });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      this.yaw = drag.yaw + (e.clientX - drag.x) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, drag.pitch + (e.clientY - drag.y) * 0.01));
      this.draw();
    });
    const end = () => { drag = null; canvas.classList.remove("dragging"); };
    canvas.addEventListener("pointerup", end);
    canvas.addEventListener("pointercancel", end);
    canvas.addEventListener("dblclick", () => { this.yaw = 0; this.pitch = 0; this.draw(); });
    this.clear();
  }

  clear() {
    const { ctx, canvas } = this;
    ctx.fillStyle = "#20242c";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#8b93a3";
    ctx.font = "14px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.fillText("the mesh appears here", canvas.width / 2, canvas.height / 2);
  }

  /** @param {Float32Array} vertices V x 3  @param {Uint32Array} faces F x 3 */
  setMesh(vertices, faces) {
    this.vertices = vertices;
    this.faces = faces;
    let min = [Infinity, Infinity, Infinity];
    let max = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < vertices.length; i += 3) {
      for (let k = 0; k < 3; k++) {
        const v = vertices[i + k];
        if (v < min[k]) min[k] = v;
        if (v > max[k]) max[k] = v;
      }
    }
    this.center = min.map((m, k) => (m + max[k]) / 2);
    this.radius = Math.max(1e-9, Math.hypot(max[0] - min[0], max[1] - min[1], max[2] - min[2]) / 2);
    this.projected = new Float32Array(vertices.length);
    this.order = new Uint32Array(faces.length / 3);
    this.depth = new Float32Array(faces.length / 3);
    this.draw();
  }

  draw() {
    if (!this.vertices || this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.paint(); });
  }

  paint() {
    const { ctx, canvas, vertices, faces, projected: p } = this;
    const w = canvas.width, h = canvas.height;
    ctx.fillStyle = "#20242c";
    ctx.fillRect(0, 0, w, h);
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw);
    const cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    const s = (0.92 * Math.min(w, h)) / (2 * this.radius);
    const [c0, c1, c2] = this.center;
    for (let i = 0; i < vertices.length; i += 3) {
      const x = vertices[i] - c0, y = vertices[i + 1] - c1, z = vertices[i + 2] - c2;
      // yaw about the vertical axis, then pitch about the horizontal one
      const x1 = cy * x + sy * z, z1 = -sy * x + cy * z;
      const y2 = cp * y - sp * z1, z2 = sp * y + cp * z1;
      p[i] = w / 2 + s * x1;
      p[i + 1] = h / 2 - s * y2; // FLAME's y is up, the canvas's down
      p[i + 2] = z2;
    }
    // cull back faces (counter-clockwise in model space faces the viewer), sort the rest far → near
    let n = 0;
    const nf = faces.length / 3;
    for (let f = 0; f < nf; f++) {
      const a = 3 * faces[3 * f], b = 3 * faces[3 * f + 1], c = 3 * faces[3 * f + 2];
      const cross = (p[b] - p[a]) * (p[c + 1] - p[a + 1]) - (p[b + 1] - p[a + 1]) * (p[c] - p[a]);
      if (cross >= 0) continue; // screen y is flipped, so front faces have a negative cross
      this.order[n] = f;
      this.depth[f] = p[a + 2] + p[b + 2] + p[c + 2];
      n++;
    }
    const order = this.order.subarray(0, n).sort((f, g) => this.depth[f] - this.depth[g]);
    // light from the viewer, a little up and to the left
    const L = [-0.35, 0.45, 0.82];
    const ln = Math.hypot(...L);
    for (const f of order) {
      const a = 3 * faces[3 * f], b = 3 * faces[3 * f + 1], c = 3 * faces[3 * f + 2];
      // normal in view space from the projected positions (orthographic: same as rotating it)
      const ux = p[b] - p[a], uy = -(p[b + 1] - p[a + 1]), uz = (p[b + 2] - p[a + 2]) * s;
      const vx = p[c] - p[a], vy = -(p[c + 1] - p[a + 1]), vz = (p[c + 2] - p[a + 2]) * s;
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      const nl = Math.hypot(nx, ny, nz) || 1;
      const d = Math.max(0, (nx * L[0] + ny * L[1] + nz * L[2]) / (nl * ln));
      const g = Math.round(40 + 190 * d);
      ctx.fillStyle = ctx.strokeStyle = `rgb(${g},${Math.round(g * 0.97)},${Math.round(g * 0.93)})`;
      ctx.beginPath();
      ctx.moveTo(p[a], p[a + 1]);
      ctx.lineTo(p[b], p[b + 1]);
      ctx.lineTo(p[c], p[c + 1]);
      ctx.closePath();
      ctx.fill();
      ctx.lineWidth = 0.5;
      ctx.stroke(); // hides the hairline seams between neighbours
    }
  }
}
