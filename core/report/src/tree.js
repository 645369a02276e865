// The report's search-tree viewer: plain JS, no library. Trees are the JSON
// files of `search.dump_trees`, embedded in <script type="application/json">
// elements with class "tree-data". Children are built when a node is first
// opened, so trees of thousands of nodes open at once.
(function () {
  "use strict";
  const root = document.getElementById("tree-viewer");
  if (!root) return;
  const dumps = Array.from(document.querySelectorAll("script.tree-data")).map((s) => JSON.parse(s.textContent));
  const pick = root.querySelector("#tree-pick");
  const colour = root.querySelector("#tree-colour");
  const view = root.querySelector("#tree-view");
  const details = root.querySelector("#tree-details");
  dumps.forEach((d, i) => {
    const option = document.createElement("option");
    option.value = String(i);
    option.textContent = `${d.episode}, decision ${d.decision} (step ${d.step}), ${d.tree.nodes.length} nodes` +
      (d.tree.solution ? ", solved" : "");
    pick.appendChild(option);
  });

  let tree = null;
  let children = [];
  let onPath = new Set();
  let scale = { visits: 1, value: [0, 1] };

  function mean(n) {
    return n.visits > 0 ? n.value_sum / n.visits : null;
  }

  function fill(n) {
    if (colour.value === "value") {
      const q = mean(n);
      if (q === null) return "#eeeeee";
      const [lo, hi] = scale.value;
      const t = hi > lo ? (q - lo) / (hi - lo) : 0.5;
      return `hsl(${Math.round(10 + 110 * t)}, 70%, ${Math.round(88 - 20 * t)}%)`;
    }
    const t = Math.log1p(n.visits) / Math.log1p(scale.visits);
    return `hsl(210, 80%, ${Math.round(96 - 46 * t)}%)`;
  }

  function label(n) {
    const q = mean(n);
    const parts = [`#${n.id}`, `depth ${n.depth}`, `N ${n.visits}`, `Q ${q === null ? "-" : q.toFixed(3)}`,
      `prior ${n.prior.toFixed(3)}`, `rho ${n.distance.toFixed(3)}`];
    if (n.success) parts.push("success");
    if (n.terminal && !n.success) parts.push("terminal");
    if (n.unexpanded) parts.push(`${n.unexpanded} unexpanded`);
    return parts.join("  ");
  }

  function row(n) {
    const li = document.createElement("li");
    li.dataset.node = String(n.id);
    const line = document.createElement("span");
    line.className = "tree-node";
    if (onPath.has(n.id)) line.classList.add(tree.solution && tree.solution.includes(n.id) ? "on-solution" : "on-executed");
    const toggle = document.createElement("button");
    toggle.className = "tree-toggle";
    toggle.textContent = children[n.id].length ? "+" : " ";
    toggle.disabled = children[n.id].length === 0;
    toggle.addEventListener("click", () => setOpen(li, li.dataset.open !== "1"));
    const text = document.createElement("span");
    text.className = "tree-label";
    text.style.background = fill(n);
    text.textContent = label(n);
    text.addEventListener("click", () => show(n));
    line.append(toggle, text);
    li.appendChild(line);
    return li;
  }

  function setOpen(li, open) {
    const id = Number(li.dataset.node);
    let list = li.querySelector(":scope > ul");
    if (open && !list) {
      list = document.createElement("ul");
      children[id].forEach((c) => list.appendChild(row(tree.nodes[c])));
      li.appendChild(list);
    }
    if (list) list.hidden = !open;
    li.dataset.open = open ? "1" : "0";
    const toggle = li.querySelector(":scope > .tree-node > .tree-toggle");
    if (children[id].length) toggle.textContent = open ? "-" : "+";
  }

  function show(n) {
    const q = mean(n);
    details.textContent = `node #${n.id}: parent ${n.parent === null ? "-" : "#" + n.parent}, candidate ${n.candidate === null ? "-" : n.candidate}, ` +
      `depth ${n.depth}, visits ${n.visits}, value sum ${n.value_sum.toFixed(4)}, mean ${q === null ? "-" : q.toFixed(4)}, ` +
      `rollout value ${n.rollout_value.toFixed(4)}, prior ${n.prior.toFixed(4)}, rho ${n.distance.toFixed(4)}, ` +
      `success ${n.success}, terminal ${n.terminal}\nedge actions (${n.edge_actions.length / tree.action_dim} steps):\n` +
      rows(n.edge_actions);
  }

  function rows(actions) {
    const a = tree.action_dim;
    const out = [];
    for (let i = 0; i < actions.length; i += a) out.push(actions.slice(i, i + a).map((x) => x.toFixed(3)).join(" "));
    return out.join("\n");
  }

  // Opens the executed path and the solution, the nodes a reader looks for first.
  function openPaths() {
    const path = tree.solution || tree.executed || [0];
    let li = view.querySelector(`li[data-node="0"]`);
    for (const id of path.slice(1)) {
      setOpen(li, true);
      li = li.querySelector(`:scope > ul > li[data-node="${id}"]`);
    }
    setOpen(view.querySelector(`li[data-node="0"]`), true);
  }

  function draw() {
    const d = dumps[Number(pick.value)];
    tree = d.tree;
    children = tree.nodes.map(() => []);
    tree.nodes.forEach((n) => { if (n.parent !== null) children[n.parent].push(n.id); });
    children.forEach((c) => c.sort((x, y) => tree.nodes[y].visits - tree.nodes[x].visits || x - y));
    onPath = new Set([...(tree.solution || []), ...(tree.executed || [])]);
    const values = tree.nodes.map(mean).filter((q) => q !== null);
    scale = { visits: Math.max(1, ...tree.nodes.map((n) => n.visits)), value: [Math.min(0, ...values), Math.max(0, ...values)] };
    view.textContent = "";
    const list = document.createElement("ul");
    list.appendChild(row(tree.nodes[0]));
    view.appendChild(list);
    openPaths();
    details.textContent = "Click a node's label for its numbers and edge actions; + and - open and close it.";
  }

  root.querySelector("#tree-expand").addEventListener("click", () => {
    // One level more under every open node.
    view.querySelectorAll("li[data-open='1'] > ul > li:not([data-open='1'])").forEach((li) => setOpen(li, true));
  });
  root.querySelector("#tree-collapse").addEventListener("click", () => draw());
  pick.addEventListener("change", draw);
  colour.addEventListener("change", () => {
    view.querySelectorAll("li").forEach((li) => {
      li.querySelector(":scope > .tree-node > .tree-label").style.background = fill(tree.nodes[Number(li.dataset.node)]);
    });
  });
  if (dumps.length) draw();
})();
