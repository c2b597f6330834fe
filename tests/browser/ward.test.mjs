// A ward-bump session in real headless Chromium, on the roughness paper's rig (five
// lights over the simulated glossy printed sheet): queue it from the form with the
// method, watch it finish, check that its card shows the method's figures (the
// texture's variance, the candidates, the texture before the bumps), open the viewer
// and check that its WebGL render with the Ward lobe is the daemon's own render, under
// the default light and under one beside the camera where the sheet's highlight lies.
// Run by tests/it/web_page.rs: `node ward.test.mjs http://127.0.0.1:PORT`. Prints one
// JSON line of what it measured; exits non-zero on the first failure.

import { chromium } from 'playwright-core';
import { canvasAndServer, check, compare } from './common.mjs';

const base = process.argv[2];
const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
const TIMEOUT_MS = 120_000;

const browser = await chromium.launch({
  executablePath,
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--disable-quic'],
});
const measured = {};
let failed = false;
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 1600 } });
  page.setDefaultTimeout(TIMEOUT_MS);
  const errors = [];
  page.on('pageerror', (e) => errors.push(`page error: ${e.message}`));
  page.on('console', (m) => m.type() === 'error' && errors.push(`console: ${m.text()} (${m.location().url})`));

  await page.goto(base);
  await page.waitForFunction(() => document.getElementById('connection').textContent === 'online');
  await page.fill('input[name=accession_number]', 'WEB-SHEET-1');
  await page.selectOption('select[name=method]', 'ward-bump');
  await page.click('#queue-submit');
  await page.waitForSelector('#live[data-state=completed]');

  await page.waitForFunction(() => {
    const figures = [...document.querySelectorAll('#gallery .card[data-id] img.figure')];
    return figures.length === 3 && figures.every((img) => img.complete && img.naturalWidth > 0);
  });
  measured.figures = await page.evaluate(() => [...document.querySelectorAll('#gallery .card[data-id] img.figure')]
    .map((img) => ({ title: img.title, width: img.naturalWidth, height: img.naturalHeight })));

  await page.click('#gallery .card[data-id] .open-viewer');
  await page.waitForSelector('#viewer-panel[data-ready=true]');
  const first = await canvasAndServer(page);
  measured.model = await page.evaluate(() => window.reflectd.viewer.header.model);
  measured.default_light = compare(first.canvas, first.server);
  // Beside the camera, 5 deg from the zenith: the highlight is in the middle of the view.
  await page.evaluate(() => window.reflectd.viewer.setAngles(45, 5));
  const near = await canvasAndServer(page);
  measured.near_camera = compare(near.canvas, near.server);
  check(errors.length === 0, errors.join('\n'));
  console.log(JSON.stringify(measured));
} catch (e) {
  console.error(e);
  failed = true;
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
