#!/usr/bin/env python3
"""Independent checks of a GLB written by `lgaa-mesh` (`crates/mesh/src/glb.rs`), run by
`crates/mesh/tests/glb.rs` and `tests/render_mesh_cli.rs` on the files they write.

Usage: check_glb.py --glb FILE.glb [--fixture mesh_glb.safetensors] [--validator validate_glb.mjs]

Always:
- the GLB container read by hand: magic, version 2, total length = file size, a JSON chunk padded
  with spaces and a BIN chunk padded with zeros, chunk lengths multiples of 4;
- the document read by pygltflib: one scene, node, mesh and TRIANGLES primitive with POSITION,
  NORMAL (unit length) and TEXCOORD_0 as float32, indices u16 below 65535 vertices else u32, in
  range; bufferView targets 34962 (attributes) / 34963 (indices), every bufferView offset a
  multiple of 4, POSITION min/max equal to the bounds of the decoded positions; the material's
  baseColorTexture and metallicRoughnessTexture PNGs embedded as bufferViews (image/png), factors
  1, doubleSided false, the sampler LINEAR / LINEAR_MIPMAP_LINEAR / CLAMP_TO_EDGE, texture sides
  powers of two, asset version 2.0, generator `lgaa ...`;
- trimesh loads it (no processing) with the same vertex and face counts and bounds;
- with --validator: the Khronos glTF validator (node) reports 0 errors and 0 warnings (its infos
  are printed).

With --fixture (`mesh_glb_reference.py`'s mesh): the decoded positions equal the fixture's z-up
positions taken to y-up by (x, y, z) -> (x, z, -y) exactly, normals to 1e-6 (the writer
renormalises in f32), uvs and faces exactly, and both textures decode to the fixture's bytes.

Prints `ok` and a JSON summary on success; exits 1 with every failed check listed otherwise.
"""

import argparse
import io
import json
import os
import struct
import subprocess
import sys

import numpy as np
import pygltflib
import trimesh
from PIL import Image

FAIL = []


def check(cond, msg):
    if not cond:
        FAIL.append(msg)
    return cond


def container(data):
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    check(magic == b"glTF", f"magic {magic!r}")
    check(version == 2, f"GLB version {version}")
    check(length == len(data), f"header length {length} != file size {len(data)}")
    off, chunks = 12, []
    while off + 8 <= len(data):
        clen, ctype = struct.unpack_from("<II", data, off)
        body = data[off + 8 : off + 8 + clen]
        check(clen % 4 == 0, f"chunk {len(chunks)} length {clen} is not a multiple of 4")
        check(off % 4 == 0, f"chunk {len(chunks)} starts at {off}, not 4-byte aligned")
        chunks.append((ctype, body))
        off += 8 + clen
    check(off == len(data), f"chunks end at {off}, file has {len(data)} bytes")
    types = [c[0] for c in chunks]
    check(types == [0x4E4F534A, 0x004E4942], f"chunk types {[hex(t) for t in types]}")
    js = chunks[0][1]
    text = js.rstrip(b" ")
    check(text.endswith(b"}"), "the JSON chunk does not end with `}` before its space padding")
    json.loads(js)  # padding with spaces keeps it valid JSON
    return json.loads(js), chunks[1][1] if len(chunks) > 1 else b""


def accessor_array(g, blob, index):
    a = g.accessors[index]
    v = g.bufferViews[a.bufferView]
    comps = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[a.type]
    dtype = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}[a.componentType]
    start = (v.byteOffset or 0) + (a.byteOffset or 0)
    check(v.byteStride in (None, 0), f"accessor {index}: interleaved (byteStride {v.byteStride})")
    n = a.count * comps
    arr = np.frombuffer(blob, dtype=dtype, count=n, offset=start)
    return arr.reshape(a.count, comps) if comps > 1 else arr


def image_bytes(g, blob, tex_index, what):
    tex = g.textures[tex_index]
    img = g.images[tex.source]
    check(img.mimeType == "image/png", f"{what}: mimeType {img.mimeType}")
    check(img.uri is None and img.bufferView is not None, f"{what}: not embedded as a bufferView")
    v = g.bufferViews[img.bufferView]
    check(v.target is None, f"{what}: image bufferView has target {v.target}")
    data = blob[v.byteOffset or 0 : (v.byteOffset or 0) + v.byteLength]
    check(data[:8] == b"\x89PNG\r\n\x1a\n", f"{what}: not PNG bytes")
    s = g.samplers[tex.sampler]
    check(
        (s.magFilter, s.minFilter, s.wrapS, s.wrapT) == (9729, 9987, 33071, 33071),
        f"{what}: sampler {(s.magFilter, s.minFilter, s.wrapS, s.wrapT)}",
    )
    im = np.array(Image.open(io.BytesIO(data)).convert("RGB"))
    h, w = im.shape[:2]
    check(w & (w - 1) == 0 and h & (h - 1) == 0, f"{what}: {w}x{h} is not power-of-two")
    return im


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--glb", required=True)
    ap.add_argument("--fixture")
    ap.add_argument("--validator")
    a = ap.parse_args()
    data = open(a.glb, "rb").read()
    doc, bin_chunk = container(data)
    trailing = len(bin_chunk) - doc["buffers"][0]["byteLength"]
    check(0 <= trailing <= 3, f"BIN chunk {len(bin_chunk)} bytes, buffer {doc['buffers'][0]['byteLength']}")

    g = pygltflib.GLTF2.load_from_bytes(data)
    blob = g.binary_blob()
    check(g.asset.version == "2.0", f"asset version {g.asset.version}")
    check((g.asset.generator or "").startswith("lgaa "), f"generator {g.asset.generator}")
    check(len(g.scenes) == 1 and len(g.nodes) == 1 and len(g.meshes) == 1, "not one scene/node/mesh")
    check(g.scene == 0 and g.scenes[0].nodes == [0] and g.nodes[0].mesh == 0, "scene wiring")
    prims = g.meshes[0].primitives
    check(len(prims) == 1, f"{len(prims)} primitives")
    p = prims[0]
    check(p.mode in (None, 4), f"mode {p.mode}")
    for i, v in enumerate(g.bufferViews):
        check((v.byteOffset or 0) % 4 == 0, f"bufferView {i} offset {v.byteOffset} not 4-aligned")
        check(v.buffer == 0, f"bufferView {i} buffer {v.buffer}")
    attrs = p.attributes
    pos = accessor_array(g, blob, attrs.POSITION)
    nrm = accessor_array(g, blob, attrs.NORMAL)
    uv = accessor_array(g, blob, attrs.TEXCOORD_0)
    idx = accessor_array(g, blob, p.indices)
    n = len(pos)
    for name, acc, typ in [("POSITION", attrs.POSITION, "VEC3"), ("NORMAL", attrs.NORMAL, "VEC3"),
                           ("TEXCOORD_0", attrs.TEXCOORD_0, "VEC2")]:
        ac = g.accessors[acc]
        check(ac.componentType == 5126 and ac.type == typ, f"{name}: {ac.componentType} {ac.type}")
        check(ac.count == n, f"{name}: count {ac.count} != {n}")
        check(g.bufferViews[ac.bufferView].target == 34962, f"{name}: target")
    ia = g.accessors[p.indices]
    want_type = 5123 if n <= 65535 else 5125
    check(ia.componentType == want_type, f"indices componentType {ia.componentType} for {n} vertices")
    check(g.bufferViews[ia.bufferView].target == 34963, "indices target")
    check(ia.count % 3 == 0 and int(idx.max()) < n, "indices not whole triangles in range")
    pa = g.accessors[attrs.POSITION]
    check(pa.min == pos.min(0).tolist() and pa.max == pos.max(0).tolist(),
          f"POSITION min/max {pa.min} {pa.max} != bounds {pos.min(0).tolist()} {pos.max(0).tolist()}")
    lens = np.linalg.norm(nrm.astype(np.float64), axis=1)
    check(np.abs(lens - 1).max() < 1e-6, f"normals off unit length by {np.abs(lens - 1).max()}")

    mat = g.materials[p.material]
    pbr = mat.pbrMetallicRoughness
    check(list(pbr.baseColorFactor) == [1, 1, 1, 1], f"baseColorFactor {pbr.baseColorFactor}")
    check(pbr.metallicFactor == 1 and pbr.roughnessFactor == 1, "metallic/roughness factors")
    check(mat.doubleSided is False or mat.doubleSided is None, "doubleSided")
    check(pbr.baseColorTexture.texCoord in (0, None), "baseColorTexture texCoord")
    check(pbr.metallicRoughnessTexture.texCoord in (0, None), "metallicRoughnessTexture texCoord")
    albedo = image_bytes(g, blob, pbr.baseColorTexture.index, "baseColorTexture")
    mr = image_bytes(g, blob, pbr.metallicRoughnessTexture.index, "metallicRoughnessTexture")

    tm = trimesh.load(io.BytesIO(data), file_type="glb", process=False, force="mesh")
    check(len(tm.vertices) == n and len(tm.faces) == ia.count // 3,
          f"trimesh: {len(tm.vertices)} vertices, {len(tm.faces)} faces")
    check(np.allclose(tm.bounds, [pos.min(0), pos.max(0)], atol=0), f"trimesh bounds {tm.bounds.tolist()}")

    if a.fixture:
        from safetensors.numpy import load_file

        fx = load_file(a.fixture)
        z = fx["positions"]
        yup = np.stack([z[:, 0], z[:, 2], -z[:, 1]], 1).astype(np.float32)
        check(pos.shape == yup.shape and np.array_equal(pos, yup), "positions != fixture in y-up")
        zn = fx["normals"]
        nyup = np.stack([zn[:, 0], zn[:, 2], -zn[:, 1]], 1)
        check(nrm.shape == nyup.shape and np.abs(nrm - nyup).max() < 1e-6, "normals != fixture in y-up")
        check(uv.shape == fx["uvs"].shape and np.array_equal(uv, fx["uvs"]), "uvs != fixture")
        check(np.array_equal(idx.astype(np.int64).reshape(-1, 3), fx["faces"]), "faces != fixture")
        check(np.array_equal(albedo, fx["albedo"].astype(np.uint8)), "albedo PNG != fixture bytes")
        check(np.array_equal(mr, fx["mr"].astype(np.uint8)), "mr PNG != fixture bytes")
        tm_yup = np.asarray(tm.vertices)
        check(np.allclose(tm_yup, yup, atol=1e-7), "trimesh vertices != fixture in y-up")

    summary = {"vertices": n, "faces": int(ia.count // 3), "index_type": ia.componentType,
               "albedo": list(albedo.shape), "mr": list(mr.shape)}
    if a.validator:
        r = subprocess.run(["node", a.validator, a.glb], capture_output=True, text=True)
        if check(r.returncode == 0, f"validator failed to run: {r.stderr.strip()}"):
            rep = json.loads(r.stdout)
            iss = rep["issues"]
            msgs = [f"{m['code']} ({m['pointer'] if 'pointer' in m else m.get('offset')}): {m['message']}"
                    for m in iss["messages"]]
            check(iss["numErrors"] == 0 and iss["numWarnings"] == 0,
                  f"validator: {iss['numErrors']} errors, {iss['numWarnings']} warnings: {msgs}")
            summary["validator"] = {"errors": iss["numErrors"], "warnings": iss["numWarnings"],
                                    "infos": iss["numInfos"], "messages": msgs,
                                    "version": rep.get("validatorVersion")}
    if FAIL:
        print(f"{a.glb}: {len(FAIL)} checks failed:", file=sys.stderr)
        for f in FAIL:
            print("  - " + f, file=sys.stderr)
        sys.exit(1)
    print("ok")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
