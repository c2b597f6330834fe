// The gallery of a photometric-sampling session in real headless Chromium: on an arm
// rig, queue a grid scan with the sampling method from the form, watch it finish, and
// check that its card shows the method's figures (σ1, the reflectance on the paper's
// sphere, the retained variability), each loaded from the API. Run by
// tests/it/web_page.rs: `node gallery.test.mjs http://127.0.0.1:PORT`. Prints one JSON
// line of what it measured; exits non-zero on the first failure.

import { chromium } from 'playwright-core';

const base = process.argv[2];
const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
const TIMEOUT_MS = 120_000;

function check(condition, message) {
  if (!condition) throw new Error(message);
}

const browser = await chromium.launch({
  executablePath,
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--disable-quic'],
});
let failed = false;
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 1600 } });
  page.setDefaultTimeout(TIMEOUT_MS);
  const errors = [];
  page.on('pageerror', (e) => errors.push(`page error: ${e.message}`));
  page.on('console', (m) => m.type() === 'error' && errors.push(`console: ${m.text()} (${m.location().url})`));

  await page.goto(base);
  await page.waitForFunction(() => document.getElementById('connection').textContent === 'online');
  await page.fill('input[name=accession_number]', 'WEB-ARM-1');
  await page.check('input[name=light_kind][value=grid]');
  await page.fill('input[name=grid_zenith]', '20, 40, 60');
  await page.fill('input[name=grid_azimuths]', '6');
  await page.selectOption('select[name=method]', 'sampling');
  await page.click('#queue-submit');
  await page.waitForSelector('#live[data-state=completed]');

  // Each figure is fetched with the token and shown once it has decoded.
  await page.waitForFunction(() => {
    const figures = [...document.querySelectorAll('#gallery .card[data-id] img.figure')];
    return figures.length === 3 && figures.every((img) => img.complete && img.naturalWidth > 0);
  });
  const figures = await page.evaluate(() => [...document.querySelectorAll('#gallery .card[data-id] img.figure')]
    .map((img) => ({ title: img.title, width: img.naturalWidth, height: img.naturalHeight })));
  check(errors.length === 0, errors.join('\n'));
  console.log(JSON.stringify({ figures }));
} catch (e) {
  console.error(e);
  failed = true;
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
