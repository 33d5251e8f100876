// The demo's pictures: the package's RGBA results onto canvases, a crop-sized render onto the
// photo through the crop transform, landmark dots, and downloads.

export function toImageData(pic) {
  if (typeof ImageData !== "undefined" && pic instanceof ImageData) return pic;
  return new ImageData(new Uint8ClampedArray(pic.data.buffer, pic.data.byteOffset, pic.data.length), pic.width, pic.height);
}

export function drawPicture(canvas, pic) {
  if (!pic) {
    canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
    return;
  }
  canvas.width = pic.width;
  canvas.height = pic.height;
  canvas.getContext("2d").putImageData(toImageData(pic), 0, 0);
}

export function pictureCanvas(pic) {
  const c = document.createElement("canvas");
  drawPicture(c, pic);
  return c;
}

/** A crop-sized render drawn onto the photo where it covers the face (its black background
 * left out), through the inverse of the photo → crop similarity `m` (3x3 row-major). */
export function drawRenderOnPhoto(ctx, render, m) {
  const data = new Uint8ClampedArray(render.data);
  for (let k = 0; k < data.length; k += 4) if (!data[k] && !data[k + 1] && !data[k + 2]) data[k + 3] = 0;
  const c = document.createElement("canvas");
  c.width = render.width;
  c.height = render.height;
  c.getContext("2d").putImageData(new ImageData(data, render.width, render.height), 0, 0);
  const det = m[0] * m[4] - m[1] * m[3];
  const [a, b, cc, d] = [m[4] / det, -m[3] / det, -m[1] / det, m[0] / det];
  ctx.save();
  ctx.setTransform(a, b, cc, d, -(a * m[2] + cc * m[5]), -(b * m[2] + d * m[5]));
  ctx.drawImage(c, 0, 0);
  ctx.restore();
}

export function dots(ctx, pts, r, color) {
  ctx.fillStyle = color;
  ctx.beginPath();
  for (let i = 0; i + 1 < pts.length; i += 2) {
    ctx.moveTo(pts[i] + r, pts[i + 1]);
    ctx.arc(pts[i], pts[i + 1], r, 0, 2 * Math.PI);
  }
  ctx.fill();
}

export function download(blob, name) {
  const url = URL.createObjectURL(blob);
  const a = Object.assign(document.createElement("a"), { href: url, download: name });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

export function downloadPicture(pic, name) {
  pictureCanvas(pic).toBlob((blob) => download(blob, name), "image/png");
}
