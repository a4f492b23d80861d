// Opens a page written by `lgaa view` in headless Chromium (file://, no server), waits for the
// mesh, checks the material three.js made of it, and renders it at given G-Objaverse cameras.
//
// Usage: node tests/js/view_glb.mjs PAGE.html CAMERAS.json SIZE OUT_DIR
//   CAMERAS.json: a G-Objaverse view or an array of them (the z-up world of `lgaa render-mesh`).
//   Writes OUT_DIR/NNN_lit.png (under the page's lighting) and OUT_DIR/NNN_unlit.png (the base
//   colour texture alone), SIZE × SIZE RGBA with alpha 0 where no surface is, and prints a JSON
//   report on stdout. Exits 1 if the material is not what the GLB describes, 2 on usage or setup.
//
// The browser is $LGAA_CHROMIUM or /usr/bin/chromium (Debian's `chromium` package); playwright-core
// drives it and never downloads one. It is looked up in $LGAA_NODE_MODULES (where .ci/run installs
// tests/js/package-lock.json), else ~/.cache/lgaa/node/node_modules, else tests/js/node_modules.
import { createRequire } from "node:module";
import { existsSync, mkdirSync, readFileSync, writeFileSync } from "node:fs";
import { homedir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath, pathToFileURL } from "node:url";

const [page, camerasFile, sizeArg, outDir] = process.argv.slice(2);
if (!outDir) {
  console.error("usage: view_glb.mjs PAGE.html CAMERAS.json SIZE OUT_DIR");
  process.exit(2);
}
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
mkdirSync(outDir, { recursive: true });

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
const pageUrl = pathToFileURL(resolve(page)).href;
const messages = [];
let failed = false;
try {
  const tab = await browser.newPage({ viewport: { width: 640, height: 480 }, deviceScaleFactor: 1 });
  tab.on("console", (m) => messages.push(`${m.type()}: ${m.text()}`));
  tab.on("pageerror", (e) => messages.push(`pageerror: ${e.message}`));
  // Anything but the page itself would be a fetch the page must not need.
  tab.on("request", (r) => {
    if (!r.url().startsWith("data:") && !r.url().startsWith("blob:") && r.url() !== pageUrl) {
      if (!r.url().endsWith("_colour.png")) messages.push(`request: ${r.url()}`);
    }
  });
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
      webgl2: typeof WebGL2RenderingContext !== "undefined" && gl instanceof WebGL2RenderingContext,
      renderer: gl.getParameter(gl.RENDERER),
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
  report.shots = shots;
  report.problems = problems;
  report.messages = messages;
  console.log(JSON.stringify(report, null, 1));
  failed = problems.length > 0;
} catch (e) {
  console.error(`view_glb.mjs: ${e.stack ?? e}\npage messages:\n${messages.join("\n")}`);
  failed = true;
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
