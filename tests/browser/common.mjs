// What the browser tests share: a failed check, comparing two renders, and the viewer's
// canvas beside the daemon's render of the same view.

export function check(condition, message) {
  if (!condition) throw new Error(message);
}

// Mean absolute difference (levels of 255) over RGB, and the share of pixels where any
// channel differs by more than `tolerance` levels.
export function compare(a, b, tolerance = 3) {
  let sum = 0;
  let off = 0;
  const pixels = a.length / 4;
  for (let p = 0; p < pixels; p++) {
    let worst = 0;
    for (let c = 0; c < 3; c++) {
      const d = Math.abs(a[p * 4 + c] - b[p * 4 + c]);
      sum += d;
      worst = Math.max(worst, d);
    }
    if (worst > tolerance) off++;
  }
  return { mean: sum / (pixels * 3), off: off / pixels };
}

// The viewer's canvas now, and the daemon's /relight render under the same light and
// white point, in the same mode with the same parameters, both as RGBA bytes, rows from
// the top. The raking mode's light is placed by each from its azimuth and elevation.
export async function canvasAndServer(page) {
  return page.evaluate(async () => {
    const { viewer, viewing, api } = window.reflectd;
    const state = viewer.state();
    const canvas = Array.from(viewer.pixels());
    const query = new URLSearchParams();
    if (state.mode !== 'raking') {
      const [x, y, z] = state.light;
      Object.entries({ x, y, z }).forEach(([k, v]) => query.set(k, v));
    }
    query.set('white', state.white);
    if (state.mode !== 'plain') query.set('mode', state.mode);
    Object.entries(state.params).forEach(([k, v]) => query.set(k, v));
    const r = await api(`/sessions/${viewing.session.id}/relight?${query}`);
    const bitmap = await createImageBitmap(await r.blob(), { colorSpaceConversion: 'none', premultiplyAlpha: 'none' });
    const c = new OffscreenCanvas(bitmap.width, bitmap.height);
    const g = c.getContext('2d');
    g.drawImage(bitmap, 0, 0);
    const server = Array.from(g.getImageData(0, 0, bitmap.width, bitmap.height).data);
    return { state, canvas, server, serverSize: [bitmap.width, bitmap.height] };
  });
}
