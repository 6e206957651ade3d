// The dashboard's drawing module for BubbleSort, as src/envs/bubblesort.rs defines it: the
// environment runs in the page and draws the array, the pointers and the observation sent.
// It implements the interface documented in app.js ("environment modules").
"use strict";

(() => {
  const { h } = hiltEnvs;
  const ACTIONS = ["ptr1left", "ptr1right", "ptr2left", "ptr2right", "swap"];
  const ACTION_GLYPH = { ptr1left: "1←", ptr1right: "1→", ptr2left: "2←", ptr2right: "2→", swap: "⇄" };
  const OBSERVATION_DIM = 22;

  /** The array and the two pointers (0-based here, 1-based on screen), clamped to the array. */
  class BubbleSortEnv {
    constructor(values) { this.values = [...values]; this.p1 = 0; this.p2 = 0; }
    get n() { return this.values.length; }
    atEnd(p) { return p === 0 || p + 1 === this.n; }
    /** The task argument handed to the root: [n]. */
    task() { return [this.n]; }
    /** onehot(a[p1]) ‖ end(p1) ‖ onehot(a[p2]) ‖ end(p2). */
    observation() {
      const o = new Array(OBSERVATION_DIM).fill(0);
      o[this.values[this.p1]] = 1;
      o[10] = this.atEnd(this.p1) ? 1 : 0;
      o[11 + this.values[this.p2]] = 1;
      o[21] = this.atEnd(this.p2) ? 1 : 0;
      return o;
    }
    act(name) {
      const last = this.n - 1;
      switch (name) {
        case "ptr1left": this.p1 = Math.max(0, this.p1 - 1); break;
        case "ptr1right": this.p1 = Math.min(last, this.p1 + 1); break;
        case "ptr2left": this.p2 = Math.max(0, this.p2 - 1); break;
        case "ptr2right": this.p2 = Math.min(last, this.p2 + 1); break;
        case "swap": [this.values[this.p1], this.values[this.p2]] = [this.values[this.p2], this.values[this.p1]]; break;
        default: throw new Error(`BubbleSort has no action ${JSON.stringify(name)}`);
      }
    }
    snapshot() { return { values: [...this.values], p1: this.p1, p2: this.p2 }; }
  }

  const isSorted = (v) => v.every((x, i) => i === 0 || v[i - 1] <= x);
  const inversions = (v) => v.reduce((s, x, i) => s + v.slice(i + 1).filter((y) => x > y).length, 0);
  /** The teacher's episode length, the final termination included: (n−1)(4n−3) + inversions + 1. */
  const teacherSteps = (v) => (v.length - 1) * (4 * v.length - 3) + inversions(v) + 1;

  function parseArray(text) {
    const parts = text.trim().split(/[\s,]+/).filter(Boolean);
    if (parts.length < 2 || parts.length > 9) throw new Error("give 2 to 9 values (BubbleSort's n ~ U{2..9})");
    return parts.map((t) => {
      if (!/^\d$/.test(t)) throw new Error(`"${t}" is not a digit 0–9`);
      return Number(t);
    });
  }

  /** The array as the policy saw it at this step (before its action), then the observation. */
  function draw(container, view) {
    const { state, observation: obs } = view;
    const maxV = 9;
    const swapping = view.action === "swap";
    const ended = view.done && view.action === null;
    const cells = state.values.map((v, i) => {
      const bar = h("div", { class: "value-bar" }, h("span", { class: "value", text: v }));
      bar.style.height = `${14 + (96 * v) / maxV}px`;
      const marks = h("div", { class: "marks" },
        i === state.p1 ? h("span", { class: "mark p1", text: "p1" }) : null,
        i === state.p2 ? h("span", { class: "mark p2", text: "p2" }) : null);
      const cls = ["cell", i === state.p1 && "at-p1", i === state.p2 && "at-p2",
        swapping && (i === state.p1 || i === state.p2) && "swapped", ended && isSorted(state.values) && "sorted"]
        .filter(Boolean).join(" ");
      return h("div", { class: cls, "data-value": v },
        h("div", { class: "column" }, bar), h("span", { class: "index", text: i + 1 }), marks);
    });
    // The observation vector that was sent, in its two one-hot groups and end flags.
    const groups = [["a[p1]", 0], ["a[p2]", 11]].map(([label, off]) =>
      h("div", { class: "obs-group" }, h("span", { class: "obs-label", text: label }),
        ...Array.from({ length: 10 }, (_, k) => h("span", { class: `obs-bit${obs[off + k] ? " on" : ""}`, text: k })),
        h("span", { class: `obs-bit flag${obs[off + 10] ? " on" : ""}`, text: "end", title: "the pointer is at an end" })));
    container.replaceChildren(
      h("h3", { text: "Array and pointers" }), h("div", { id: "array", class: "array" }, cells),
      h("h3", { text: "Observation sent" }), h("div", { id: "observation", class: "observation" }, groups));
  }

  hiltEnvs.register("bubblesort", {
    title: "BubbleSort",
    instanceLabel: "Array",
    example: "3 1 2",
    actions: ACTIONS,
    randomInstance() {
      const n = 2 + Math.floor(Math.random() * 8);
      return Array.from({ length: n }, () => Math.floor(Math.random() * 10)).join(" ");
    },
    start(text) {
      const values = parseArray(text);
      return { instance: values, episode: new BubbleSortEnv(values) };
    },
    glyph: (action) => ACTION_GLYPH[action],
    draw,
    facts: (view, values) => [
      ["Pointers", `p1 = ${view.state.p1 + 1}, p2 = ${view.state.p2 + 1} (of ${view.state.values.length})`],
      ["Teacher", `${teacherSteps(values)} steps`],
    ],
    teacherSteps,
    result(values, frames) {
      const last = frames[frames.length - 1].state;
      const sorted = isSorted(last.values);
      const same = frames.length === teacherSteps(values);
      return {
        solved: sorted,
        text: `Terminated after ${frames.length} steps · ${sorted ? "sorted ✓" : "not sorted ✗"}` +
          (same ? " · as long as the teacher's episode" : ` · the teacher takes ${teacherSteps(values)}`),
      };
    },
  });
})();
