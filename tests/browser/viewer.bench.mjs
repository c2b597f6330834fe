// How fast the relighting viewer is in this machine's Chromium (SwiftShader: WebGL on
// the CPU, as in CI): the time to open a finished session's viewer (fetch the model,
// upload its textures, draw once) and the median time of a render under a new light.
// Not a test: run it against a daemon with a completed session, e.g.
//   cargo run --release -- serve --bind 127.0.0.1:8092 &
//   curl -XPOST -H 'content-type: application/json' \
//        -d '{"artwork":{"accession_number":"BENCH-1"}}' http://127.0.0.1:8092/api/v1/queue
//   (wait for it to complete) node tests/browser/viewer.bench.mjs http://127.0.0.1:8092

import { chromium } from 'playwright-core';

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--disable-quic'],
});
const page = await browser.newPage({ viewport: { width: 1280, height: 1000 } });
await page.goto(process.argv[2]);
await page.waitForSelector('#gallery .card[data-id] .open-viewer');
const opened = Date.now();
await page.click('#gallery .card[data-id] .open-viewer');
await page.waitForSelector('#viewer-panel[data-ready=true]');
const openMs = Date.now() - opened;
const render = await page.evaluate(() => {
  const { viewer } = window.reflectd;
  const gl = viewer.gl;
  const pixel = new Uint8Array(4);
  const times = [];
  for (let k = 0; k < 21; k++) {
    const t = performance.now();
    viewer.setAngles(k * 17, 40);
    // Reading a pixel waits for the draw (finish() does not, in Chromium).
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    times.push(performance.now() - t);
  }
  times.sort((a, b) => a - b);
  return { width: viewer.header.width, height: viewer.header.height, median_ms: times[10] };
});
console.log(JSON.stringify({ open_ms: openMs, ...render }));
await browser.close();
