// Opens a page written by `lgaa view` in headless Chromium (file://, no server), waits for the
// mesh, checks the material three.js made of it, and renders it at given G-Objaverse cameras.
//
// Usage: node tests/js/view_glb.mjs CAMERAS.json SIZE PAGE.html OUT_DIR [PAGE2.html OUT_DIR2 …]
//   CAMERAS.json: a G-Objaverse view or an array of them (the z-up world of `lgaa render-mesh`).
//   Per page, writes OUT_DIR/NNN_lit.png (under the page's lighting) and OUT_DIR/NNN_unlit.png
//   (the base colour texture alone), SIZE × SIZE RGBA with alpha 0 where no surface is. Prints a
//   JSON report on stdout ({pages: [one per page]}). Exits 1 if a material is not what the GLB
//   describes or a page fails, 2 on usage or setup. One browser serves all pages.
//
// The browser is $LGAA_CHROMIUM or /usr/bin/chromium (Debian's `chromium` package); playwright-core
// drives it and never downloads one. It is looked up in $LGAA_NODE_MODULES (where .ci/run installs
// tests/js/package-lock.json), else ~/.cache/lgaa/node/node_modules, else tests/js/node_modules.
import { createRequire } from "node:module";
import { existsSync, mkdirSync, readFileSync, writeFileSync } from "node:fs";
import { homedir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath, pathToFileURL } from "node:url";

const [camerasFile, sizeArg, ...rest] = process.argv.slice(2);
if (rest.length < 2 || rest.length % 2 !== 0) {
  console.error("usage: view_glb.mjs CAMERAS.json SIZE PAGE.html OUT_DIR [PAGE2.html OUT_DIR2 …]");
  process.exit(2);
}
const jobs = [];
for (let i = 0; i < rest.length; i += 2) jobs.push({ page: rest[i], outDir: rest[i + 1] });
const size = Number(sizeArg);
const candidates = [
  process.env.LGAA_NODE_MODULES,
  join(homedir(), ".cache", "lgaa", "node", "node_modules"),
  join(dirname(fileURLToPath(import.meta.url)), "node_modules"),
].filter(Boolean);
const modules = candidates.find((d) => existsSync(join(d, "playwright-core")));
if (!modules) {
  console.error(
    `playwright-core not found in ${candidates.join(", ")}: run .ci/run, or ` +
      "`npm ci --prefix ~/.cache/lgaa/node` with tests/js/package*.json copied there",
  );
  process.exit(2);
}
const executablePath = process.env.LGAA_CHROMIUM || "/usr/bin/chromium";
if (!existsSync(executablePath)) {
  console.error(`${executablePath} not found: apt-get install chromium (or set LGAA_CHROMIUM)`);
  process.exit(2);
}
const { chromium } = createRequire(join(dirname(modules), "resolve.js"))("playwright-core");

let cameras = JSON.parse(readFileSync(camerasFile, "utf8"));
if (!Array.isArray(cameras)) cameras = [cameras];

// launch() gives a fresh temporary profile. No GPU here: WebGL runs on SwiftShader, which
// Chromium only offers for WebGL when asked to (--enable-unsafe-swiftshader).
const browser = await chromium.launch({
  executablePath,
  headless: true,
  args: [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
  ],
});
const pages = [];
let failed = false;
// One page: load it, check the material, render every camera lit and unlit.
async function run(tab, { page, outDir }) {
  const pageUrl = pathToFileURL(resolve(page)).href;
  const messages = [];
  tab.on("console", (m) => messages.push(`${m.type()}: ${m.text()}`));
  tab.on("pageerror", (e) => messages.push(`pageerror: ${e.message}`));
  // Anything but the page itself (and the turntable images it links) would be a fetch the page
  // must not need.
  tab.on("request", (r) => {
    const u = r.url();
    if (!u.startsWith("data:") && !u.startsWith("blob:") && u !== pageUrl && !u.endsWith("_colour.png")) {
      messages.push(`request: ${u}`);
    }
  });
  mkdirSync(outDir, { recursive: true });
  await tab.goto(pageUrl);
  await tab.waitForFunction(() => window.lgaaViewer !== undefined, null, { timeout: 60000 });
  await tab.evaluate(() => window.lgaaViewer.ready);
  const report = await tab.evaluate(() => {
    const v = window.lgaaViewer;
    const m = v.material;
    const gl = v.renderer.getContext();
    return {
      material: m.type,
      map: m.map ? { colorSpace: m.map.colorSpace, flipY: m.map.flipY, width: m.map.image.width } : null,
      srgb_colour_space: m.map?.colorSpace === "srgb",
      metalness_map_is_roughness_map: m.metalnessMap !== null && m.metalnessMap === m.roughnessMap,
      mr_colour_space: m.metalnessMap?.colorSpace ?? null,
      metalness: m.metalness,
      roughness: m.roughness,
      vertices: v.mesh.geometry.attributes.position.count,
      environment: v.scene.environment !== null,
      webgl2: typeof WebGL2RenderingContext !== "undefined" && gl instanceof WebGL2RenderingContext,
      tone_mapping: v.renderer.toneMapping,
      output_colour_space: v.renderer.outputColorSpace,
    };
  });
  const problems = [];
  if (report.material !== "MeshStandardMaterial") problems.push(`material ${report.material}`);
  if (!report.srgb_colour_space) problems.push(`base colour map colour space ${JSON.stringify(report.map)}`);
  if (!report.metalness_map_is_roughness_map) problems.push("metalnessMap is not roughnessMap");
  // glTF's metallic-roughness texture holds linear values.
  if (report.mr_colour_space === "srgb") problems.push("metallic-roughness map marked sRGB");
  const shots = [];
  for (let i = 0; i < cameras.length; i++) {
    const name = String(i).padStart(3, "0");
    for (const unlit of [false, true]) {
      const url = await tab.evaluate(
        ([cam, s, u]) => {
          const v = window.lgaaViewer;
          v.setSize(s, s);
          v.setCamera(cam);
          v.setUnlit(u);
          const png = v.snapshot();
          v.setUnlit(false);
          return png;
        },
        [cameras[i], size, unlit],
      );
      const file = join(outDir, `${name}_${unlit ? "unlit" : "lit"}.png`);
      writeFileSync(file, Buffer.from(url.slice(url.indexOf(",") + 1), "base64"));
      shots.push(file);
    }
  }
  Object.assign(report, { page, shots, problems, messages });
  return report;
}
try {
  for (const job of jobs) {
    const tab = await browser.newPage({ viewport: { width: 640, height: 480 }, deviceScaleFactor: 1 });
    try {
      const report = await run(tab, job);
      failed ||= report.problems.length > 0;
      pages.push(report);
    } finally {
      await tab.close();
    }
  }
  console.log(JSON.stringify({ pages }, null, 1));
} catch (e) {
  console.error(`view_glb.mjs: ${e.stack ?? e}\npages so far: ${JSON.stringify(pages)}`);
  failed = true;
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
