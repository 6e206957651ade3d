// The dashboard's drawing module for the maze, as src/envs/maze.rs defines it: the environment
// runs in the page and draws the grid, its walls and doors, the goal, the agent's trail and the
// option in force at each step (the innermost procedure of the step's call stack).
// It implements the interface documented in app.js ("environment modules").
"use strict";

(() => {
  const { h } = hiltEnvs;
  const SVG_NS = "http://www.w3.org/2000/svg";
  const SIZE = 17;
  const CELLS = SIZE * SIZE;
  const HORIZON = 100;
  const ACTIONS = ["north", "south", "west", "east"];
  const MOVES = { north: [0, -1], south: [0, 1], west: [-1, 0], east: [1, 0] };
  const ACTION_GLYPH = { north: "↑", south: "↓", west: "←", east: "→" };
  const CORNERS = [[1, 1], [1, 15], [15, 1], [15, 15]];
  const OPTION_COLOR = {
    go_north: "#4c6ef5", go_south: "#e8590c", go_west: "#2f9e44", go_east: "#ae3ec9", stay: "#f59f00",
  };
  const OTHER_COLOR = "#868e96";

  const onWallLine = (x, y) => x % 4 === 0 || y % 4 === 0;
  const key = (x, y) => x * SIZE + y; // the observation's row is x, as in maze.rs
  const same = (a, b) => a[0] === b[0] && a[1] === b[1];

  /** The 3 cells of interior wall segment s (0..24), in maze.rs's order. */
  function segmentCells(s) {
    const wall = 4 * (1 + Math.floor((s % 12) / 4));
    const room = 4 * (s % 4);
    return s < 12 ? [1, 2, 3].map((k) => [wall, room + k]) : [1, 2, 3].map((k) => [room + k, wall]);
  }

  /** A map { start, goal, doors: [[x, y]], wall: bool[289] }; throws on an invalid one. */
  function makeMap(start, goal, doors) {
    const isCorner = (p) => CORNERS.some((c) => same(c, p));
    if (!isCorner(start) || !isCorner(goal)) throw new Error("start and goal must be corners: 1,1 1,15 15,1 or 15,15");
    if (same(start, goal)) throw new Error("start and goal must differ");
    const wall = Array.from({ length: CELLS }, (_, i) => onWallLine(Math.floor(i / SIZE), i % SIZE));
    const used = new Set();
    for (const d of doors) {
      const s = [...Array(24).keys()].find((k) => segmentCells(k).some((c) => same(c, d)));
      if (s === undefined) throw new Error(`${d.join(",")} is not a door cell (a wall cell between two rooms, not a crossing)`);
      if (used.has(s)) throw new Error(`${d.join(",")}: that wall segment already has a door`);
      used.add(s);
      wall[key(d[0], d[1])] = false;
    }
    return { start, goal, doors, wall };
  }

  /** Breadth-first distance from start to goal over free cells, or null. */
  function shortestPath(map) {
    const dist = new Map([[key(...map.start), 0]]);
    const queue = [map.start];
    while (queue.length) {
      const p = queue.shift();
      if (same(p, map.goal)) return dist.get(key(...p));
      for (const [dx, dy] of Object.values(MOVES)) {
        const q = [p[0] + dx, p[1] + dy];
        if (q[0] < 0 || q[1] < 0 || q[0] >= SIZE || q[1] >= SIZE || map.wall[key(...q)] || dist.has(key(...q))) continue;
        dist.set(key(...q), dist.get(key(...p)) + 1);
        queue.push(q);
      }
    }
    return null;
  }

  let episodes = 0;

  /** One episode: the authors' moves (into a wall a move happens; from a wall only onto a
   *  visited cell), frozen on the goal. */
  class MazeEnv {
    constructor(map) {
      this.map = map;
      this.id = ++episodes;
      this.pos = [...map.start];
      this.trail = [[...map.start]];
      this.visited = new Set([key(...map.start)]);
    }
    wallAt(p) { return this.map.wall[key(p[0], p[1])]; }
    atGoal() { return same(this.pos, this.map.goal); }
    /** The maze's task is empty: the observation shows the goal. */
    task() { return []; }
    /** [c][x][y]: agent 0.4; walls 1.0 and visited cells −0.5; goal −1.0. */
    observation() {
      const o = new Array(3 * CELLS).fill(0);
      o[key(...this.pos)] = 0.4;
      for (let i = 0; i < CELLS; i++) {
        if (this.map.wall[i]) o[CELLS + i] = 1;
        else if (this.visited.has(i)) o[CELLS + i] = -0.5;
      }
      o[2 * CELLS + key(...this.map.goal)] = -1;
      return o;
    }
    act(name) {
      const m = MOVES[name];
      if (!m) throw new Error(`the maze has no action ${JSON.stringify(name)}`);
      if (!this.atGoal()) {
        const next = [this.pos[0] + m[0], this.pos[1] + m[1]];
        const inside = next.every((v) => v >= 0 && v < SIZE);
        if (!this.wallAt(this.pos)) this.pos = next;
        else if (inside && this.visited.has(key(...next))) this.pos = next;
        if (!this.wallAt(this.pos) && !this.atGoal()) this.visited.add(key(...this.pos));
      }
      this.trail.push([...this.pos]);
    }
    snapshot() {
      return { episode: this.id, map: this.map, pos: [...this.pos], trail: this.trail.map((p) => [...p]) };
    }
  }

  /** "start 1,1; goal 15,15; doors 4,2 8,5 …" */
  function formatInstance(map) {
    return `start ${map.start.join(",")}; goal ${map.goal.join(",")}; doors ${map.doors.map((d) => d.join(",")).join(" ")}`;
  }

  function parseInstance(text) {
    const pair = (s, what) => {
      const m = /^\s*(\d+)\s*,\s*(\d+)\s*$/.exec(s || "");
      if (!m) throw new Error(`${what}: write a cell as x,y`);
      return [Number(m[1]), Number(m[2])];
    };
    const field = (name) => {
      const m = new RegExp(`${name}\\s+([^;]*)`).exec(text);
      if (!m) throw new Error(`missing "${name} …" (e.g. "start 1,1; goal 15,15; doors 4,2 8,6 …")`);
      return m[1].trim();
    };
    const doors = field("doors").split(/\s+/).filter(Boolean).map((d) => pair(d, "doors"));
    const map = makeMap(pair(field("start"), "start"), pair(field("goal"), "goal"), doors);
    if (shortestPath(map) === null) throw new Error("the goal cannot be reached from the start");
    return map;
  }

  /** A random map by maze.rs's rules (10–21 doors, reachable, ≥ 9 room hops), from the
   *  page's own random numbers (not one of the seeded maps of `hilt gen maze`). */
  function randomMap() {
    const pick = (n) => Math.floor(Math.random() * n);
    for (;;) {
      const segments = [...Array(24).keys()].sort(() => Math.random() - 0.5);
      const open = 10 + pick(12);
      const doors = segments.slice(0, open).map((s) => segmentCells(s)[pick(3)]);
      const start = CORNERS[pick(4)];
      const others = CORNERS.filter((c) => !same(c, start));
      const map = makeMap(start, others[pick(3)], doors);
      if (roomHops(map) >= 9) return map;
    }
  }

  function roomHops(map) {
    const roomOf = (p) => Math.floor(p[0] / 4) * 4 + Math.floor(p[1] / 4);
    const edges = map.doors.map((d) => (d[0] % 4 === 0
      ? [roomOf([d[0] - 1, d[1]]), roomOf([d[0] + 1, d[1]])]
      : [roomOf([d[0], d[1] - 1]), roomOf([d[0], d[1] + 1])]));
    const dist = new Map([[roomOf(map.start), 0]]);
    const queue = [roomOf(map.start)];
    while (queue.length) {
      const r = queue.shift();
      for (const [a, b] of edges) {
        const n = a === r ? b : b === r ? a : null;
        if (n !== null && !dist.has(n)) { dist.set(n, dist.get(r) + 1); queue.push(n); }
      }
    }
    return dist.has(roomOf(map.goal)) ? dist.get(roomOf(map.goal)) : -1;
  }

  // The option in force at each step of each episode, as the viewer showed the steps (draw
  // sees one frame at a time; the frames of an episode are drawn in order as they arrive).
  const optionsSeen = new Map();
  const innermost = (stack) => (stack && stack.length ? stack[stack.length - 1] : null);

  function svg(tag, attrs, text) {
    const el = document.createElementNS(SVG_NS, tag);
    for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
    if (text !== undefined) el.textContent = text;
    return el;
  }

  /** The grid as the policy saw it at this step (before its action). */
  function draw(container, view) {
    const { state } = view;
    const { map } = state;
    const step = state.trail.length - 1;
    let seen = optionsSeen.get(state.episode);
    if (!seen) { seen = []; optionsSeen.set(state.episode, seen); }
    const option = innermost(view.stack);
    if (option) seen[step] = option;
    const S = 22;
    const grid = svg("svg", {
      id: "maze", class: "maze", viewBox: `0 0 ${SIZE * S} ${SIZE * S}`,
      width: SIZE * S, height: SIZE * S, role: "img",
      "aria-label": `maze, agent at ${state.pos.join(",")}, goal at ${map.goal.join(",")}`,
    });
    const visited = new Set(state.trail.filter((p) => !map.wall[key(...p)] && !same(p, map.goal)).map((p) => key(...p)));
    for (let x = 0; x < SIZE; x++) {
      for (let y = 0; y < SIZE; y++) {
        const wall = map.wall[key(x, y)];
        const door = !wall && onWallLine(x, y);
        const fill = wall ? "#343a40" : same([x, y], map.goal) ? "#ffd43b" : visited.has(key(x, y)) ? "#d3f9d8"
          : door ? "#e9ecef" : "#ffffff";
        grid.append(svg("rect", {
          x: x * S, y: y * S, width: S, height: S, fill, stroke: "#dee2e6", "stroke-width": 0.5,
          "data-cell": `${x},${y}`, class: wall ? "wall" : door ? "door" : same([x, y], map.goal) ? "goal" : "free",
        }));
      }
    }
    // The trail, each move coloured by the option in force when it was taken.
    const c = (p) => p.map((v) => v * S + S / 2);
    for (let t = 0; t + 1 < state.trail.length; t++) {
      const [x1, y1] = c(state.trail[t]);
      const [x2, y2] = c(state.trail[t + 1]);
      grid.append(svg("line", {
        x1, y1, x2, y2, stroke: OPTION_COLOR[seen[t]] || OTHER_COLOR, "stroke-width": 4, "stroke-linecap": "round",
        class: "trail", "data-step": t + 1, "data-option": seen[t] || "",
      }));
    }
    const [ax, ay] = c(state.pos);
    grid.append(svg("circle", { cx: ax, cy: ay, r: S * 0.32, fill: "#e03131", class: "agent" }));
    const [sx, sy] = c(map.start);
    grid.append(svg("text", { x: sx, y: sy + 4, "text-anchor": "middle", "font-size": 11, "font-weight": 700 }, "S"));
    const [gx, gy] = c(map.goal);
    grid.append(svg("text", { x: gx, y: gy + 4, "text-anchor": "middle", "font-size": 11, "font-weight": 700 }, "G"));
    const legend = h("div", { class: "legend" }, Object.entries(OPTION_COLOR).map(([name, color]) =>
      h("span", { "data-option": name, style: `margin-right:10px;${name === option ? "font-weight:700" : ""}` },
        h("span", { style: `display:inline-block;width:10px;height:10px;margin-right:3px;background:${color}` }), name)));
    container.replaceChildren(
      h("h3", { text: `Maze · step ${step + 1}${option ? ` · in ${option}` : ""}` }),
      h("div", { id: "maze-view", "data-option": option || "" }, grid), legend);
  }

  hiltEnvs.register("maze", {
    title: "Maze",
    instanceLabel: "Map",
    example: "start 1,1; goal 15,1; doors 4,3 4,5 4,14 8,10 12,1 12,5 12,14 3,4 10,4 13,4 2,8 10,8 13,8 3,12 6,12 10,12 13,12",
    actions: ACTIONS,
    randomInstance: () => formatInstance(randomMap()),
    start(text) {
      const map = parseInstance(text);
      return { instance: map, episode: new MazeEnv(map) };
    },
    glyph: (action) => ACTION_GLYPH[action],
    draw,
    facts: (view, map) => [
      ["Agent", `${view.state.pos.join(",")}${map.wall[key(...view.state.pos)] ? " (trapped in a wall)" : ""}`],
      ["Goal", `${map.goal.join(",")}, ${shortestPath(map)} steps away by the shortest path`],
      ["Option", innermost(view.stack) || "–"],
    ],
    result(map, frames) {
      const reached = frames.slice(0, HORIZON + 1).findIndex((f) => same(f.state.pos, map.goal));
      return {
        solved: reached >= 0,
        text: reached >= 0
          ? `Reached the goal in ${reached} steps ✓ · shortest path ${shortestPath(map)}`
          : `Did not reach the goal within ${HORIZON} steps ✗`,
      };
    },
  });
})();
