// The daemon's web page in real headless Chromium (Debian's chromium, driven by
// playwright-core): queue a scan from the form, lay the white board when the live view
// asks and confirm it (twice: board down, board away), watch it finish, open
// the relighting viewer, check that its WebGL render is the daemon's own render of the
// fitted model under the same light, drag the light and check that the canvas changes
// (and still matches), render each enhancement mode and check it against the daemon's
// render of the same mode, switch to a map, then queue another scan and stop it with the
// emergency stop. Run by tests/it/web_page.rs: `node page.test.mjs http://127.0.0.1:PORT`.
// Prints one JSON line of what it measured; exits non-zero on the first failure.

import { readFileSync } from 'node:fs';
import { chromium } from 'playwright-core';
import { canvasAndServer, check, compare } from './common.mjs';

const base = process.argv[2];
const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
const TIMEOUT_MS = 120_000;

// The live session waits for the operator: its message says `asked`; confirm it.
async function confirmWhenAsked(page, asked) {
  await page.waitForSelector('#live[data-state=waiting]');
  const message = await page.textContent('#live-message');
  check(message.includes(asked), `the live view asks: ${message}`);
  check(await page.locator('#lights .light.lit').count() === 0, 'a light is on while the operator is asked');
  await page.click('#live-actions button[data-action=confirm]');
  await page.waitForSelector('#live:not([data-state=waiting])');
}

const browser = await chromium.launch({
  executablePath,
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--disable-quic'],
});
const measured = {};
let failed = false;
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 1600 }, acceptDownloads: true });
  page.setDefaultTimeout(TIMEOUT_MS);
  const errors = [];
  page.on('pageerror', (e) => errors.push(`page error: ${e.message}`));
  page.on('console', (m) => m.type() === 'error' && errors.push(`console: ${m.text()} (${m.location().url})`));

  await page.goto(base);
  await page.waitForFunction(() => document.getElementById('connection').textContent === 'online');
  const lights = await page.locator('#lights .light').count();
  const rig = await page.evaluate(async () => (await window.reflectd.api('/rig')).json());
  check(lights === rig.lights, `the rig panel shows ${lights} lights; the rig has ${rig.lights}`);

  // Queue a scan of every other LED with a bracket of its own from the form, and watch
  // it finish.
  await page.fill('input[name=accession_number]', 'WEB-1');
  await page.fill('input[name=title]', 'Queued from the page');
  await page.check('input[name=light_kind][value=subset]');
  await page.fill('input[name=subset]', '0, 2, 4, 6, 8, 10, 12, 14');
  await page.fill('input[name=bracket]', '0.002, 0.008, 0.032');
  await page.selectOption('select[name=sensitivity]', 'low');
  await page.click('#queue-submit');
  await page.waitForSelector('#sessions tbody tr[data-state]');
  await confirmWhenAsked(page, 'lay the white board (reflectance 0.95)');
  await confirmWhenAsked(page, 'take the white board away');
  await page.waitForSelector('#live[data-state=completed]');
  const frames = await page.locator('#live-log li', { hasText: /^.*frame \d+ of \d+/ }).count();
  const total = await page.evaluate(async () => (await (await window.reflectd.api('/sessions')).json())[0].progress.frames_total);
  check(frames === total && total === 16, `the live log shows ${frames} frames; the session has ${total}`);
  const stack = await page.evaluate(async () => {
    const [s] = await (await window.reflectd.api('/sessions')).json();
    return (await window.reflectd.api(`/sessions/${s.id}/stack`)).json();
  });
  const leds = stack.frames.map((f) => f.led).join(',');
  check(leds === '0,2,4,6,8,10,12,14', `the stack's LEDs are ${leds}`);
  check(stack.frames.every((f) => f.exposures_s.join(',') === '0.002,0.008,0.032'), 'the stack was not taken with the bracket from the form');
  check(await page.locator('#live-frame').isVisible(), 'the live view shows no frame');
  check((await page.textContent('#live-counts')).startsWith(`${total} of ${total} frames`), 'the live progress is not complete');
  // The artwork's light dose: this session's, its category's budget, used and left.
  const dose = await page.textContent('#live-dose');
  check(/^Light dose: \d+\.\d{4} lx·h this session \(predicted \d+\.\d{4} lx·h\) · budget 600000\.0 lx·h a year \(sensitivity low\), used \d+\.\d{4} lx·h, left 599999\.\d lx·h$/.test(dose), `the live dose reads ${dose}`);
  measured.frames = frames;

  // The gallery's card offers the exports: the mesh downloads as a PLY named for the
  // session.
  const [download] = await Promise.all([
    page.waitForEvent('download'),
    page.click('#gallery .card[data-id] [data-export="surface.ply"]'),
  ]);
  const downloaded = download.suggestedFilename();
  check(downloaded.endsWith('-surface.ply'), `the mesh downloads as ${downloaded}`);
  const head = readFileSync(await download.path()).subarray(0, 4).toString();
  check(head === 'ply\n', `the downloaded mesh starts ${JSON.stringify(head)}`);
  measured.download = downloaded;

  // The gallery's card opens the viewer.
  await page.click('#gallery .card[data-id] .open-viewer');
  await page.waitForSelector('#viewer-panel[data-ready=true]');
  check(errors.length === 0, errors.join('\n'));

  const before = await canvasAndServer(page);
  check(before.serverSize[0] === before.state.width && before.serverSize[1] === before.state.height,
    `the canvas is ${before.state.width} x ${before.state.height}, the daemon's render ${before.serverSize}`);
  const lit = before.canvas.filter((v, i) => i % 4 !== 3 && v > 0).length;
  check(lit > before.canvas.length / 2, `the canvas is mostly black (${lit} lit channels)`);
  const same = compare(before.canvas, before.server);
  measured.default_light = { ...same, light: before.state.light };
  check(same.mean < 1.0 && same.off < 0.01, `the WebGL render differs from the daemon's under the default light: ${JSON.stringify(same)}`);

  // Drag the light to the upper right of the painting: 0.6 and 0.4 of the way from the
  // centre to the edges is azimuth 33.7 deg, zenith 0.72 of the rim's 80 deg.
  const box = await page.locator('#viewer-canvas').boundingBox();
  const cx = box.x + box.width / 2;
  const cy = box.y + box.height / 2;
  await page.mouse.move(cx, cy);
  await page.mouse.down();
  for (let k = 1; k <= 10; k++) await page.mouse.move(cx + (0.3 * box.width * k) / 10, cy - (0.2 * box.height * k) / 10);
  await page.mouse.up();
  const after = await canvasAndServer(page);
  check(Math.abs(after.state.azimuthDeg - 33.7) < 1 && Math.abs(after.state.zenithDeg - 57.7) < 1,
    `the drag put the light at azimuth ${after.state.azimuthDeg}, zenith ${after.state.zenithDeg}`);
  const moved = compare(before.canvas, after.canvas, 8);
  measured.drag = { azimuth_deg: after.state.azimuthDeg, zenith_deg: after.state.zenithDeg, changed: moved };
  check(moved.mean > 3 && moved.off > 0.2, `dragging the light barely changed the canvas: ${JSON.stringify(moved)}`);
  const stillSame = compare(after.canvas, after.server);
  measured.dragged_light = stillSame;
  check(stillSame.mean < 1.0 && stillSame.off < 0.01, `after the drag the WebGL render differs from the daemon's: ${JSON.stringify(stillSame)}`);
  // SCREENSHOT=file.png keeps a picture of the page for a person to look at.
  if (process.env.SCREENSHOT) await page.screenshot({ path: process.env.SCREENSHOT, fullPage: true });
  const readout = await page.textContent('#viewer-readout');
  check(readout.includes(`azimuth ${after.state.azimuthDeg.toFixed(0)}°`), `the readout says ${readout}`);

  // Each enhancement mode, with some of its parameters changed from their defaults
  // (filled in as an operator would): the canvas is the daemon's render of the same
  // mode, light and parameters to the same tolerance as the plain render, and differs
  // from the plain render. The light goes to zenith 20 deg at the dragged azimuth, where
  // the lobe's highlights and the diffuse gain's shading fall on the painting; raking
  // keeps the azimuth.
  await page.evaluate(({ azimuth }) => window.reflectd.viewer.setAngles(azimuth, 20), { azimuth: after.state.azimuthDeg });
  const plain20 = await canvasAndServer(page);
  const baseSame = compare(plain20.canvas, plain20.server);
  check(baseSame.mean < 1.0 && baseSame.off < 0.01, `at zenith 20 deg the WebGL render differs from the daemon's: ${JSON.stringify(baseSame)}`);
  const modes = {
    specular: { exponent: '50' },
    'diffuse-gain': { gain: '3' },
    unsharp: { gain: '2', radius: '2' },
    raking: { elevation: '10' },
  };
  measured.modes = {};
  for (const [mode, fields] of Object.entries(modes)) {
    await page.selectOption('#viewer-mode', mode);
    for (const [name, value] of Object.entries(fields)) await page.fill(`#viewer-params input[name=${name}]`, value);
    const got = await canvasAndServer(page);
    check(got.state.mode === mode, `the viewer is in mode ${got.state.mode}, not ${mode}`);
    for (const [name, value] of Object.entries(fields)) {
      check(got.state.params[name] === Number(value), `${mode}: ${name} is ${got.state.params[name]}, not ${value}`);
    }
    const agree = compare(got.canvas, got.server);
    const changed = compare(plain20.canvas, got.canvas, 8);
    // The share of pixels lit (any channel above 8 levels), so a dark render cannot
    // agree trivially.
    let lit = 0;
    for (let i = 0; i < got.canvas.length; i += 4) if (Math.max(...got.canvas.slice(i, i + 3)) > 8) lit++;
    lit /= got.canvas.length / 4;
    measured.modes[mode] = { ...agree, changed: changed.mean, lit, params: got.state.params };
    check(lit > 0.5, `in mode ${mode} only ${lit} of the canvas is lit`);
    check(agree.mean < 1.0 && agree.off < 0.01, `in mode ${mode} the WebGL render differs from the daemon's: ${JSON.stringify(agree)}`);
    check(changed.mean > 2, `mode ${mode} barely changed the canvas: ${JSON.stringify(changed)}`);
    if (mode === 'specular') {
      // No colour: every pixel grey to within a level.
      let coloured = 0;
      for (let i = 0; i < got.canvas.length; i += 4) {
        const [r, g, b] = got.canvas.slice(i, i + 3);
        if (Math.max(r, g, b) - Math.min(r, g, b) > 1) coloured++;
      }
      measured.modes.specular.coloured = coloured;
      check(coloured === 0, `specular enhancement left ${coloured} pixels coloured`);
    }
    if (mode === 'raking') {
      check(Math.abs(got.state.azimuthDeg - after.state.azimuthDeg) < 1e-9 && Math.abs(got.state.zenithDeg - 80) < 1e-9,
        `the raking light is at azimuth ${got.state.azimuthDeg}, zenith ${got.state.zenithDeg}`);
    }
  }
  // Back to the fitted model: the canvas is the plain render again.
  await page.selectOption('#viewer-mode', 'plain');
  const plainAgain = await canvasAndServer(page);
  check(compare(plainAgain.canvas, plain20.canvas, 0).off === 0, 'back in the plain mode the canvas is not the plain render');

  // Switch to the normal map.
  await page.click('#viewer-maps button[data-map=normal]');
  await page.waitForFunction(() => { const m = document.getElementById('viewer-map'); return !m.hidden && m.complete && m.naturalWidth > 0; });
  check(!(await page.locator('#viewer-canvas').isVisible()), 'the canvas is still shown over the normal map');

  // The rig panel heard every light go on: the first scan's 8 lights, twice (board and
  // painting).
  const switched = Number(await page.getAttribute('#lights', 'data-switched-on'));
  check(switched === 16, `the rig panel heard ${switched} lights go on`);

  // Another scan (the form's light choice back to all), stopped from the rig panel when,
  // its white board taken, it asks for the board to be taken away.
  await page.fill('input[name=accession_number]', 'WEB-2');
  await page.check('input[name=light_kind][value=all]');
  await page.click('#queue-submit');
  await confirmWhenAsked(page, 'lay the white board');
  await page.waitForSelector('#live[data-state=waiting]');
  await page.click('#estop');
  await page.waitForSelector('#live[data-state=aborted]');
  const rigAfter = await page.evaluate(async () => (await window.reflectd.api('/rig')).json());
  check(rigAfter.lit === null && rigAfter.session === null, `after the emergency stop the rig is ${JSON.stringify(rigAfter)}`);
  await page.waitForFunction(() => document.getElementById('rig-lit').textContent === 'none');
  check(await page.locator('#lights .light.lit').count() === 0, 'the rig panel still shows a light on');
  check(errors.length === 0, errors.join('\n'));
} catch (e) {
  failed = true;
  console.error(e.stack || String(e));
} finally {
  await browser.close();
}
console.log(JSON.stringify(measured));
process.exit(failed ? 1 : 0);
