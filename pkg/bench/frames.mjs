// Synthetic video frames for the package's track test and benchmark.

/** The photo (`{data, width, height}`, RGBA) moved by (dx, dy) whole pixels, edges repeated:
 * the same size. */
export function shifted({ data, width, height }, dx, dy) {
  const out = new Uint8ClampedArray(data.length);
  for (let y = 0; y < height; y++) {
    const sy = Math.min(height - 1, Math.max(0, y - dy));
    for (let x = 0; x < width; x++) {
      const sx = Math.min(width - 1, Math.max(0, x - dx));
      out.set(data.subarray(4 * (sy * width + sx), 4 * (sy * width + sx) + 4), 4 * (y * width + x));
    }
  }
  return { data: out, width, height };
}
