"""Maze layouts -> MJCF: parsing, committed scenes, rough walls, bad input, user layouts.

The geometry here is recomputed in the test from the raw JSON and the generated XML (its
own polygon clipping, no code from ``aslam.scenes.maze``), so a wrong generator fails.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from aslam.scenes import LayoutError, layout_to_mjcf, load_layouts, write_scenes
from aslam.scenes.registry import compose_scene, spawn_regions

REPO = Path(__file__).resolve().parent.parent
MJCF_DIR = REPO / "assets" / "mjcf"
LAYOUT_FILE = REPO / "assets" / "layouts" / "paper_mazes.json"

TOL = 1e-6
GEN_TOL = 5e-5
"""Geometry read back from generated MJCF: positions are written with 6 significant digits."""

# --- the test's own 2D geometry --------------------------------------------------------------


def rect_poly(x: float, y: float, w: float, h: float) -> np.ndarray:
  """Counter-clockwise corners of an axis-aligned rectangle [x, y, width, height]."""
  return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], dtype=np.float64)


def ccw(poly: np.ndarray) -> np.ndarray:
  """The polygon in counter-clockwise order (shoelace sign)."""
  return poly if area(poly) > 0 else poly[::-1].copy()


def area(poly: np.ndarray) -> float:
  """Signed shoelace area: 0.5 * sum(x_i y_{i+1} - x_{i+1} y_i)."""
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def clip_area(subject: np.ndarray, clip: np.ndarray) -> float:
  """Area of the intersection of two convex polygons (Sutherland-Hodgman clipping).

  The subject is clipped against each edge of the CCW clip polygon: points p with
  cross(b - a, p - a) >= 0 lie inside the half-plane left of edge a -> b.
  """
  out = [tuple(p) for p in subject]
  clip = ccw(clip)
  for i in range(len(clip)):
    a, b = clip[i], clip[(i + 1) % len(clip)]
    ex, ey = b - a
    inp, out = out, []
    if not inp:
      break

    def side(p, a=a, ex=ex, ey=ey):
      return ex * (p[1] - a[1]) - ey * (p[0] - a[0])

    for j in range(len(inp)):
      p, q = inp[j], inp[(j + 1) % len(inp)]
      sp, sq = side(p), side(q)
      if sp >= 0:
        out.append(p)
      if (sp >= 0) != (sq >= 0):
        t = sp / (sp - sq)
        out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
  return abs(area(np.array(out))) if len(out) >= 3 else 0.0


def box_footprint(pos: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
  """CCW corners of a box geom seen from above: centre pos, half sizes, rotation yaw about z."""
  c, s = math.cos(yaw), math.sin(yaw)
  local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * half[:2]
  return local @ np.array([[c, s], [-s, c]]) + pos[:2]


def point_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float = TOL) -> bool:
  """|cross| / |b - a| is the distance to the line; the projection must lie within [0, |b - a|]."""
  d = b - a
  length = float(np.linalg.norm(d))
  dist = abs(d[0] * (p[1] - a[1]) - d[1] * (p[0] - a[0])) / length
  t = float(np.dot(p - a, d)) / length
  return dist < tol and -tol <= t <= length + tol


def parse_geoms(xml_text: str) -> list[dict]:
  """Worldbody geoms of a generated scene: name, class, type, pos, size, yaw (from euler)."""
  root = ET.fromstring(xml_text)
  out = []
  for g in root.find("worldbody").findall("geom"):
    euler = [float(v) for v in g.get("euler", "0 0 0").split()]
    out.append(
      {
        "name": g.get("name"),
        "class": g.get("class"),
        "type": g.get("type", "box"),
        "pos": np.array([float(v) for v in g.get("pos", "0 0 0").split()]),
        "size": np.array([float(v) for v in g.get("size", "0 0 0").split()]),
        "yaw": euler[2],
      }
    )
  return out


def raw_obstacles(raw: dict, scene: str) -> list[np.ndarray]:
  """Border and rectangle/triangle obstacles of a raw layout, in the MJCF (arena-centred) frame."""
  w, h = raw["arena"]
  b = raw["border_thickness"]
  shift = np.array([w / 2, h / 2])
  polys = [rect_poly(0, 0, w, b), rect_poly(0, h - b, w, b), rect_poly(0, b, b, h - 2 * b), rect_poly(w - b, b, b, h - 2 * b)]
  polys += [rect_poly(*r) for r in raw[scene]["rects"]]
  polys += [ccw(np.array(t, dtype=np.float64).reshape(3, 2)) for t in raw[scene].get("tris", [])]
  return [p - shift for p in polys]


def eligible_segments(obstacles: list[np.ndarray], interior: np.ndarray, length: float, depth: float) -> list[np.ndarray]:
  """Edge segments whose outward length x depth box lies in the interior and overlaps no obstacle.

  Segments are cut from each edge's start vertex in CCW order, floor(L / length) per edge.
  """
  out = []
  for poly in obstacles:
    for i in range(len(poly)):
      a, b = poly[i], poly[(i + 1) % len(poly)]
      edge_len = float(np.linalg.norm(b - a))
      t = (b - a) / edge_len
      n = np.array([t[1], -t[0]])  # right of a CCW edge = outside
      for k in range(int(math.floor(edge_len / length + 1e-6))):
        p0 = a + t * k * length
        p1 = p0 + t * length
        box = np.array([p0, p1, p1 + n * depth, p0 + n * depth])
        inside = np.all(box >= interior.min(0) - TOL) and np.all(box <= interior.max(0) + TOL)
        if inside and all(clip_area(box, o) < 1e-9 for o in obstacles):
          out.append(box)
  return out


def check_bumps(bumps: list[np.ndarray], obstacles: list[np.ndarray], interior: np.ndarray, length: float, depth: float, tol: float = TOL) -> None:
  """Every bump: length x depth, one long side on an obstacle edge, inside the interior, no overlaps.

  ``tol`` is the positional tolerance; an overlap is an intersection area above tol * length.
  """
  for k, bump in enumerate(bumps):
    sides = [np.linalg.norm(bump[(i + 1) % 4] - bump[i]) for i in range(4)]
    # a rectangle whose sides alternate length, depth (or depth, length when length == depth)
    assert sorted(sides) == pytest.approx(sorted([length, length, depth, depth]), abs=tol), f"bump {k} sides {sides}"
    assert sides[0] == pytest.approx(sides[2], abs=tol) and sides[1] == pytest.approx(sides[3], abs=tol)
    on_edge = False
    for i in range(4):
      p, q = bump[i], bump[(i + 1) % 4]
      if abs(np.linalg.norm(q - p) - length) > tol:
        continue
      for poly in obstacles:
        for j in range(len(poly)):
          a, b = poly[j], poly[(j + 1) % len(poly)]
          if point_on_segment(p, a, b, tol) and point_on_segment(q, a, b, tol):
            on_edge = True
    assert on_edge, f"bump {k} {bump.tolist()} has no long side on an obstacle edge"
    assert np.all(bump >= interior.min(0) - tol) and np.all(bump <= interior.max(0) + tol), f"bump {k} leaves the interior"
    for j, o in enumerate(obstacles):
      assert clip_area(bump, o) < tol * length, f"bump {k} overlaps obstacle {j}"
    for j, other in enumerate(bumps[:k]):
      assert clip_area(bump, other) < tol * length, f"bump {k} overlaps bump {j}"


# --- fixtures ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def raw() -> dict:
  return json.loads(LAYOUT_FILE.read_text())


@pytest.fixture(scope="module")
def layouts():
  from aslam.scenes.maze import LayoutWarning

  with pytest.warns(LayoutWarning, match=r"env3: overlapping obstacles: rects\[4\] and rects\[6\]"):  # the paper's env3 has one overlap
    return load_layouts(LAYOUT_FILE)


# --- parsing ----------------------------------------------------------------------------------


def test_load_paper_layouts(raw, layouts):
  """Every object with 'rects' is a scene; numbers are carried over unchanged."""
  assert set(layouts) == {"env1", "env2", "env3"}  # "spawn" and "units" are not scenes
  for name, lay in layouts.items():
    assert lay.name == name
    assert lay.arena == (10.0, 10.0)
    assert lay.border == 0.26 and lay.wall_height == 0.5
    assert [list(r) for r in lay.rects] == raw[name]["rects"]
    assert [list(t) for t in lay.tris] == raw[name]["tris"]
    assert lay.spawn_regions is None
  assert len(layouts["env1"].rects) == 6 and len(layouts["env2"].tris) == 1 and len(layouts["env3"].rects) == 11
  rough = layouts["env1"].rough
  assert (rough.depth, rough.length, rough.probability, rough.seed) == (0.1, 0.1, 0.35, 0)
  assert layouts["env2"].rough is None and layouts["env3"].rough is None


@pytest.mark.parametrize("name", ["env1", "env2", "env3"])
def test_committed_scene_matches_generator(layouts, name):
  """assets/mjcf/<name>.xml is exactly what the generator writes today (no drift)."""
  committed = (MJCF_DIR / f"{name}.xml").read_text()
  regenerated = layout_to_mjcf(layouts[name], source=f"{LAYOUT_FILE.name}:{name}")
  assert committed == regenerated, f"{name}.xml is stale: run `make scenes` (tools/maze2mjcf.py) and commit the result"


@pytest.mark.parametrize("name", ["env1", "env2", "env3"])
def test_committed_scene_geometry(raw, name):
  """Border, rectangles and triangles land where the layout says, centred on the origin."""
  geoms = {g["name"]: g for g in parse_geoms((MJCF_DIR / f"{name}.xml").read_text())}
  w, h = raw["arena"]
  hz = raw["wall_height"] / 2
  for i, (x, y, rw, rh) in enumerate(raw[name]["rects"]):
    g = geoms[f"rect_{i}"]
    # layout (x + w/2, y + h/2) -> world (x + w/2 - 5, y + h/2 - 5) for a 10 x 10 arena
    assert g["pos"] == pytest.approx([x + rw / 2 - w / 2, y + rh / 2 - h / 2, hz], abs=TOL)
    assert g["size"] == pytest.approx([rw / 2, rh / 2, hz], abs=TOL)
  b = raw["border_thickness"]
  assert geoms["border_south"]["pos"] == pytest.approx([0, -h / 2 + b / 2, hz], abs=TOL)
  assert geoms["border_east"]["size"] == pytest.approx([b / 2, h / 2 - b, hz], abs=TOL)
  model = mujoco.MjModel.from_xml_path(str(MJCF_DIR / f"{name}.xml"))
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  for i, t in enumerate(raw[name]["tris"]):
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"tri_{i}")
    mid = model.geom_dataid[gid]
    va, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
    world = model.mesh_vert[va : va + nv] @ data.geom_xmat[gid].reshape(3, 3).T + data.geom_xpos[gid]
    expect = np.array(t).reshape(3, 2) - [w / 2, h / 2]
    for p in expect:  # each layout corner is a prism vertex, at the floor and at the wall top
      assert np.min(np.linalg.norm(world - [*p, 0.0], axis=1)) < 1e-5
      assert np.min(np.linalg.norm(world - [*p, 2 * hz], axis=1)) < 1e-5
  # every obstacle is a wall: group 0, contype 1, conaffinity 2 (lidar-visible, robot-touchable)
  for g in range(model.ngeom):
    gname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    if gname == "floor":
      assert (model.geom_contype[g], model.geom_conaffinity[g], model.geom_group[g]) == (0, 0, 2)
    else:
      assert (model.geom_contype[g], model.geom_conaffinity[g], model.geom_group[g]) == (1, 2, 0), gname


# --- rough walls ------------------------------------------------------------------------------


@pytest.mark.slow
def test_env1_rough_walls(raw):
  """Env1's bumps: 0.1 x 0.1, on obstacle edges, in free space, no overlaps, ~35 % of eligible segments."""
  rw = raw["env1"]["rough_walls"]
  length, depth, prob = rw["bump_length"], rw["bump_depth"], rw["bump_probability"]
  geoms = parse_geoms((MJCF_DIR / "env1.xml").read_text())
  bump_geoms = [g for g in geoms if g["name"].startswith("bump_")]
  for g in bump_geoms:
    assert g["class"] == "wall"
    assert g["pos"][2] == pytest.approx(raw["wall_height"] / 2) and g["size"][2] == pytest.approx(raw["wall_height"] / 2)
  bumps = [box_footprint(g["pos"], g["size"], g["yaw"]) for g in bump_geoms]
  obstacles = raw_obstacles(raw, "env1")
  w, h = raw["arena"]
  b = raw["border_thickness"]
  interior = rect_poly(-w / 2 + b, -h / 2 + b, w - 2 * b, h - 2 * b)
  check_bumps(bumps, obstacles, interior, length, depth)
  eligible = eligible_segments(obstacles, interior, length, depth)
  # binomial: n ~ 500 eligible segments, sd of the fraction sqrt(0.35 * 0.65 / 500) = 0.021
  frac = len(bumps) / len(eligible)
  assert len(eligible) > 300
  assert abs(frac - prob) < 0.05, f"{len(bumps)} bumps on {len(eligible)} eligible segments: {frac:.3f}"
  # every bump sits on one eligible segment (a bump is one whole segment, never shifted along it)
  keys = {tuple(np.round(np.sort(e, axis=0).ravel(), 6)) for e in eligible}
  for k, bump in enumerate(bumps):
    assert tuple(np.round(np.sort(bump, axis=0).ravel(), 6)) in keys, f"bump {k} is not on the segment grid"


@pytest.mark.parametrize("name", ["env2", "env3"])
def test_test_scenes_are_smooth(name):
  names = [g["name"] for g in parse_geoms((MJCF_DIR / f"{name}.xml").read_text())]
  assert not [n for n in names if n.startswith("bump")]


# --- a user's own layout ----------------------------------------------------------------------

USER_LAYOUT = {
  "arena": [4.0, 3.0],
  "border_thickness": 0.1,
  "wall_height": 0.4,
  "mini": {
    "rects": [[1.0, 1.0, 0.5, 0.8]],
    # clockwise on purpose: the generator must orient it itself
    "tris": [[2.5, 0.5, 3.0, 1.5, 3.5, 0.5]],
    "rough_walls": {"bump_depth": 0.05, "bump_length": 0.2, "bump_probability": 0.5, "seed": 3},
    "spawn_regions": [[0.2, 2.0, 3.8, 2.8]],
  },
  "flat": {"rects": [[1.0, 1.0, 0.5, 0.8]]},
}


@pytest.fixture(scope="module")
def user_scenes(tmp_path_factory) -> dict[str, Path]:
  d = tmp_path_factory.mktemp("user_layout")
  (d / "mine.json").write_text(json.dumps(USER_LAYOUT))
  return {p.stem: p for p in write_scenes(d / "mine.json", d / "out")}


def test_user_layout_converts_and_loads(user_scenes):
  """write_scenes writes one file per scene; each compiles in MuJoCo and composes with the robot."""
  assert set(user_scenes) == {"mini", "flat"}
  for path in user_scenes.values():
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.ngeom >= 1 + 4 + 1  # floor, border, the rectangle
    composed, robot = compose_scene(path)
    assert composed.ngeom > model.ngeom and robot.lidar_pos == pytest.approx((-0.032, 0.0, 0.182))
  # the spawn region [0.2, 2.0, 3.8, 2.8] in a 4 x 3 arena -> world [-1.8, 0.5, 1.8, 1.3]
  model, _ = compose_scene(user_scenes["mini"])
  assert spawn_regions(model) == pytest.approx(np.array([[-1.8, 0.5, 1.8, 1.3]]), abs=TOL)
  # without spawn_regions: the whole interior inside the border
  model, _ = compose_scene(user_scenes["flat"])
  assert spawn_regions(model) == pytest.approx(np.array([[-1.9, -1.4, 1.9, 1.4]]), abs=TOL)


def test_user_layout_rough_walls(user_scenes):
  """Asymmetric bumps (0.2 along the edge, 0.05 deep), also on the slanted triangle edges."""
  raw = USER_LAYOUT
  geoms = parse_geoms(user_scenes["mini"].read_text())
  bumps = [box_footprint(g["pos"], g["size"], g["yaw"]) for g in geoms if g["name"].startswith("bump_")]
  obstacles = raw_obstacles(raw, "mini")
  interior = rect_poly(-1.9, -1.4, 3.8, 2.8)
  check_bumps(bumps, obstacles, interior, length=0.2, depth=0.05, tol=GEN_TOL)
  eligible = eligible_segments(obstacles, interior, 0.2, 0.05)
  assert 0.3 < len(bumps) / len(eligible) < 0.7  # probability 0.5 on ~80 segments (sd 0.056)
  # the slanted triangle edges carry rotated bumps: the triangle's side normals are not axis-aligned
  tri = obstacles[-1]
  on_tri = [bp for bp in bumps if any(point_on_segment(p, tri[i], tri[(i + 1) % 3], GEN_TOL) for p in bp for i in range(3))]
  assert any(abs(math.remainder(math.atan2(*(bp[1] - bp[0])[::-1]), math.pi / 2)) > 0.1 for bp in on_tri)
  assert not [g for g in parse_geoms(user_scenes["flat"].read_text()) if g["name"].startswith("bump_")]


def test_user_layout_is_reproducible(tmp_path):
  """Same layout -> same text; another seed -> other bumps."""
  path = tmp_path / "mine.json"
  path.write_text(json.dumps(USER_LAYOUT))
  a = layout_to_mjcf(load_layouts(path)["mini"])
  assert a == layout_to_mjcf(load_layouts(path)["mini"])
  other = json.loads(json.dumps(USER_LAYOUT))
  other["mini"]["rough_walls"]["seed"] = 4
  path.write_text(json.dumps(other))
  assert layout_to_mjcf(load_layouts(path)["mini"]) != a


def test_maze2mjcf_tool(tmp_path):
  """The command-line tool writes the chosen scenes of a layout file."""
  (tmp_path / "mine.json").write_text(json.dumps(USER_LAYOUT))
  res = subprocess.run(
    [sys.executable, str(REPO / "tools" / "maze2mjcf.py"), str(tmp_path / "mine.json"), "--out-dir", str(tmp_path / "o"), "--names", "flat"],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 0, res.stderr
  assert (tmp_path / "o" / "flat.xml").exists() and not (tmp_path / "o" / "mini.xml").exists()
  mujoco.MjModel.from_xml_path(str(tmp_path / "o" / "flat.xml"))


# --- bad input --------------------------------------------------------------------------------

GOOD_HEAD = {"arena": [4.0, 4.0], "border_thickness": 0.1, "wall_height": 0.5}


def _scene(**entries) -> dict:
  return {**GOOD_HEAD, "mymaze": {"rects": [[1.0, 1.0, 1.0, 1.0]], **entries}}


BAD_LAYOUTS = [
  ("{", "not valid JSON"),
  ("[]", "top level must be an object"),
  (json.dumps({"border_thickness": 0.1, "wall_height": 0.5, "m": {"rects": []}}), "missing 'arena'"),
  (json.dumps({**GOOD_HEAD, "arena": [0.1, 4.0]}), "make no room"),
  (json.dumps({**GOOD_HEAD, "arena": [4.0]}), "arena"),
  (json.dumps(GOOD_HEAD), "no scene"),
  (json.dumps(_scene(rects=[[0, 0, 1, 1], [1, 2, 3]])), "mymaze.rects[1]"),
  (json.dumps(_scene(rects=[[0, 0, -1, 1]])), "mymaze.rects[0]"),
  (json.dumps(_scene(rects=[[0, 0, "wide", 1]])), "mymaze.rects[0]"),
  ('{"arena": [4, 4], "border_thickness": 0.1, "wall_height": 0.5, "mymaze": {"rects": [[0, 0, NaN, 1]]}}', "mymaze.rects[0]"),
  (json.dumps(_scene(tris=[[0, 0, 1, 1, 2, 2]])), "mymaze.tris[0]"),
  (json.dumps(_scene(tris=[[0, 0, 1, 0, 1]])), "mymaze.tris[0]"),
  (json.dumps(_scene(rough_walls={"bump_probability": 1.5})), "mymaze.rough_walls"),
  (json.dumps(_scene(rough_walls={"bump_depth": -0.1})), "mymaze.rough_walls"),
  (json.dumps(_scene(spawn_regions=[[0, 0, 1]])), "mymaze.spawn_regions[0]"),
  # entries of the wrong type
  (json.dumps(_scene(rects=5)), "mymaze.rects"),
  (json.dumps(_scene(tris={"a": 1})), "mymaze.tris"),
  (json.dumps(_scene(rough_walls=[0.1])), "mymaze.rough_walls"),
  (json.dumps(_scene(rough_walls={"bump_depth": "deep"})), "mymaze.rough_walls"),
  (json.dumps(_scene(spawn_regions=7)), "mymaze.spawn_regions"),
  (json.dumps({**GOOD_HEAD, "border_thickness": "thin", "m": {"rects": []}}), "border_thickness"),
  # issue 25: numeric strings and booleans are no numbers (the schema's own docs)
  (json.dumps(_scene(rects=[["1", 2, 3, 4]])), "mymaze.rects[0]: expected numbers"),
  (json.dumps(_scene(rects=[[True, 2, 3, 4]])), "mymaze.rects[0]: expected numbers"),
  (json.dumps(_scene(circles=[[1, 1, True]])), "mymaze.circles[0]: expected numbers"),
  (json.dumps({**GOOD_HEAD, "wall_height": True, "m": {"rects": []}}), "wall_height: expected a number"),
  (json.dumps({**GOOD_HEAD, "arena": ["4", 4], "m": {"rects": []}}), "arena: expected numbers"),
  ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
]


@pytest.mark.parametrize(("text", "needle"), BAD_LAYOUTS, ids=[n for _, n in BAD_LAYOUTS])
def test_bad_layout_names_the_entry(tmp_path, text, needle):
  path = tmp_path / "bad.json"
  path.write_text(text)
  with pytest.raises(LayoutError) as e:
    load_layouts(path)
  assert needle in str(e.value)


def test_missing_layout_file_and_unknown_scene(tmp_path):
  with pytest.raises(LayoutError, match="not found"):
    load_layouts(tmp_path / "absent.json")
  (tmp_path / "ok.json").write_text(json.dumps(_scene()))
  with pytest.raises(LayoutError, match="nosuchmaze"):
    write_scenes(tmp_path / "ok.json", tmp_path / "out", ["nosuchmaze"])
  assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


# --- hostile layouts --------------------------------------------------------------------------

HOSTILE_NAMES = ["../../escaped", "/tmp/abs_escape_aslam", "a/b", "..", ".hidden", 'q"><geom name="x', "a&b<c>--d", "new\nline"]


def test_hostile_names_stay_inside_out_dir(tmp_path):
  """Layout keys with ../, absolute paths or XML metacharacters: files only inside --out-dir, valid XML, name kept in model=."""
  layout = {**GOOD_HEAD, **{n: {"rects": [[1.0, 1.0, 1.0, 1.0]]} for n in HOSTILE_NAMES}}
  (tmp_path / "hostile.json").write_text(json.dumps(layout))
  out = tmp_path / "deep" / "out"
  written = write_scenes(tmp_path / "hostile.json", out)
  assert len(written) == len(HOSTILE_NAMES)
  for p in written:
    assert p.resolve().parent == out.resolve() and not p.name.startswith(".")
  assert sorted(p.name for p in (tmp_path).rglob("*.xml")) == sorted(p.name for p in written)
  assert not Path("/tmp/abs_escape_aslam.xml").exists() and not (tmp_path / "escaped.xml").exists()
  models = set()
  for p in written:
    root = ET.parse(p).getroot()  # well-formed XML (an unescaped quote or '-->' would break it)
    models.add(root.get("model"))
    assert [c for c in root if c.tag == "worldbody"] and not root.findall(".//geom[@name='x']")
    mujoco.MjModel.from_xml_path(str(p))
  assert models == set(HOSTILE_NAMES)
  # two names that map to the same file are refused before anything is written
  (tmp_path / "clash.json").write_text(json.dumps({**GOOD_HEAD, "a/b": {"rects": []}, "a_b": {"rects": []}}))
  with pytest.raises(LayoutError, match="a_b.xml"):
    write_scenes(tmp_path / "clash.json", tmp_path / "clash")
  assert not (tmp_path / "clash").exists()


def test_comment_text_is_escaped():
  from aslam.scenes.maze import xml_comment_text

  for evil in ["x-->y", "a--b", "line\nbreak", "end-", "---->"]:
    safe = xml_comment_text(evil)
    assert "--" not in safe and "\n" not in safe and not safe.endswith("-")
    ET.fromstring(f"<a><!-- {safe} --></a>")


@pytest.mark.parametrize(
  ("entries", "needle"),
  [
    ({"spawn_regions": [[100.0, 100.0, 101.0, 101.0]]}, "spawn_regions[0]"),
    ({"spawn_regions": [[0.0, 0.0, 1.0, 1.0]]}, "interior"),  # overlaps the border
    ({"spawn_regions": [[2.0, 2.0, 1.0, 3.0]]}, "x_max > x_min"),
    ({"spawn_regions": []}, "empty"),
    ({"rects": [[3.5, 1.0, 1.0, 1.0]]}, "rects[0]: reaches outside the arena"),
    ({"rects": [], "tris": [[0.5, 0.5, 1.0, -0.5, 1.5, 0.5]]}, "tris[0]: reaches outside"),
  ],
)
def test_layout_geometry_is_checked(tmp_path, entries, needle):
  path = tmp_path / "bad.json"
  path.write_text(json.dumps(_scene(**entries)))
  with pytest.raises(LayoutError) as e:
    load_layouts(path)
  assert needle in str(e.value)


def test_overlapping_rects_warn(tmp_path):
  from aslam.scenes.maze import LayoutWarning

  path = tmp_path / "ov.json"
  path.write_text(json.dumps(_scene(rects=[[1.0, 1.0, 1.0, 1.0], [1.5, 1.5, 1.0, 1.0], [3.0, 3.0, 0.5, 0.5]])))
  with pytest.warns(LayoutWarning, match=r"rects\[0\] and rects\[1\]"):
    load_layouts(path)
  path.write_text(json.dumps(_scene(rects=[[1.0, 1.0, 1.0, 1.0], [2.0, 1.0, 1.0, 1.0]])))  # sharing an edge is fine
  import warnings

  with warnings.catch_warnings():
    warnings.simplefilter("error", LayoutWarning)
    load_layouts(path)


@pytest.mark.slow
def test_large_rough_arena_is_fast_and_bounded(tmp_path):
  """The bump test uses a spatial hash: a 40 m arena with 150 rects and 5 cm bumps (~6,400 of
  them; quadratic tests took ~20 s) takes a few seconds; a 1 mm bump length is refused by size."""
  import random
  import time

  rng = random.Random(0)
  rects = []
  for _ in range(150):
    x, y = rng.uniform(1, 38), rng.uniform(1, 38)
    rects.append([x, y, min(rng.uniform(0.3, 1.5), 39.5 - x), min(rng.uniform(0.3, 1.5), 39.5 - y)])
  rough = {"bump_depth": 0.05, "bump_length": 0.05, "bump_probability": 0.5}
  layout = {"arena": [40, 40], "border_thickness": 0.2, "wall_height": 0.5, "big": {"rects": rects, "rough_walls": rough}}
  (tmp_path / "big.json").write_text(json.dumps(layout))
  import warnings

  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    lay = load_layouts(tmp_path / "big.json")["big"]
  t0 = time.perf_counter()
  text = layout_to_mjcf(lay)
  assert time.perf_counter() - t0 < 8.0
  assert text.count('name="bump_') > 5000
  layout["big"]["rough_walls"] = {**rough, "bump_length": 0.001}
  (tmp_path / "big.json").write_text(json.dumps(layout))
  with pytest.raises(LayoutError, match="max_geoms"), warnings.catch_warnings():
    warnings.simplefilter("ignore")
    load_layouts(tmp_path / "big.json")
  from aslam.scenes.maze import LayoutLimits

  with pytest.raises(LayoutError, match="max_arena"):
    load_layouts(tmp_path / "big.json", LayoutLimits(max_arena=10.0))


@pytest.mark.slow
def test_maze2mjcf_cli_errors_are_one_line(tmp_path):
  """A bad layout or an unwritable --out-dir: status 2, one line naming the problem, nothing written."""
  (tmp_path / "bad.json").write_text(json.dumps(_scene(spawn_regions=[[100.0, 100.0, 101.0, 101.0]])))
  blocker = tmp_path / "file"
  blocker.write_text("x")
  cases = [
    ([str(tmp_path / "bad.json"), "--out-dir", str(tmp_path / "o")], "spawn_regions[0]"),
    ([str(tmp_path / "absent.json"), "--out-dir", str(tmp_path / "o")], "absent.json"),
    ([str(LAYOUT_FILE), "--out-dir", str(blocker / "sub")], "not a folder"),
  ]
  for args, needle in cases:
    res = subprocess.run([sys.executable, "-m", "aslam", "maze2mjcf", *args], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_a_layout_file_for_training_names_no_flag_that_train_lacks(tmp_path):
  """Issue 25 (low): the limit error for --env.sim.layouts.file named --limits.max-obstacles, which train does not have."""
  from aslam.sim.layouts import LayoutPoolConfig, bank_from_scene

  layout = {**GOOD_HEAD, "crowded": {"rects": [[1.0, 1.0, 0.1, 0.1]] * 100_001}}
  (tmp_path / "crowded.json").write_text(json.dumps(layout))
  with pytest.raises(LayoutError) as e:
    bank_from_scene("procedural", LayoutPoolConfig(file=str(tmp_path / "crowded.json")))
  assert "max_obstacles" in str(e.value) and "--limits.max-obstacles" not in str(e.value).replace("maze2mjcf --limits.max-obstacles", ""), e.value
  with pytest.raises(LayoutError, match="raise it with --limits.max-obstacles"):
    load_layouts(tmp_path / "crowded.json")  # maze2mjcf's own option
