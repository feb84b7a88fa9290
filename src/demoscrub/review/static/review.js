// The review page: selection, keys, filters; verdicts are saved by the server one at a time.
(() => {
  "use strict";
  const body = document.body;
  const items = Array.from(document.getElementById("items").children);
  const total = items.length;
  for (const [i, verdict] of Object.entries(JSON.parse(document.getElementById("verdicts").textContent))) {
    items[Number(i)].dataset.d = verdict;
  }
  const $ = (id) => document.getElementById(id);
  let current = -1;
  let saving = 0;
  // Changes go out one after another, so the server sees them in the order the teacher made them.
  let queue = Promise.resolve();

  const shown = (li) => {
    const f = body.dataset.filter;
    return f === "all" || (f === "pending" ? li.dataset.d === "" : li.dataset.d === f);
  };
  const step = (from, dir) => {
    for (let i = from + dir; i >= 0 && i < total; i += dir) if (shown(items[i])) return i;
    return -1;
  };

  function setSaving(delta) {
    saving += delta;
    body.dataset.saving = String(saving);
  }

  function describe(d) {
    const verdict = items[d.index].dataset.d;
    $("detail-id").textContent = d.id;
    const parts = [`rank ${d.index + 1} of ${total}`, `score ${d.score.toPrecision(4)}`];
    if (d.episode !== null && d.rows === 1) parts.push(`episode ${d.episode}`);
    if (d.rows > 1) parts.push(`${d.rows} frames`);
    if (d.proposed) parts.push("Algorithm 1 removes it");
    if (d.why) parts.push(`why: ${d.why}`);
    parts.push(verdict === "" ? "pending" : verdict === "keep" ? "kept" : "removed");
    $("detail-facts").textContent = parts.join(" · ");
    $("detail-facts").className = verdict ? `verdict-${verdict}` : "";
  }

  async function select(i) {
    if (i < 0 || i >= total) return;
    if (current >= 0) items[current].classList.remove("current");
    current = i;
    const li = items[i];
    li.classList.add("current");
    li.scrollIntoView({ block: "nearest" });
    const response = await fetch(`/api/item/${i}`);
    if (!response.ok || current !== i) return;
    const d = await response.json();
    if (current !== i) return;
    describe(d);
    const pictures = $("pictures");
    pictures.replaceChildren(...d.pictures.map((kind) => {
      const img = document.createElement("img");
      img.alt = `${kind} picture`;
      img.dataset.kind = kind;
      img.src = `/picture/${i}/${kind}.png`;
      return img;
    }));
    const rows = d.columns.map(([name, value]) => {
      const tr = document.createElement("tr");
      for (const text of [name, String(value)]) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.append(td);
      }
      return tr;
    });
    $("columns").tBodies[0].replaceChildren(...rows);
    body.dataset.selected = String(i);
  }

  function progress(r) {
    $("reviewed").textContent = String(r.reviewed);
  }

  function send(url, payload) {
    setSaving(1);
    const done = queue.then(async () => {
      const response = await fetch(url, {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify(payload),
      });
      if (!response.ok) throw new Error(`${url}: ${response.status} ${await response.text()}`);
      return response.json();
    });
    queue = done.catch(() => {}).finally(() => setSaving(-1));
    return done.catch((error) => { $("error").textContent = `not saved: ${error.message}`; throw error; });
  }

  function decide(decision) {
    if (current < 0) return;
    const i = current;
    const before = items[i].dataset.d;
    items[i].dataset.d = decision;
    send("/api/decide", { index: i, decision }).then(progress, () => { items[i].dataset.d = before; });
    const next = step(i, 1);
    select(next >= 0 ? next : shown(items[i]) ? i : step(i, -1));
  }

  function undo() {
    send("/api/undo", {}).then((r) => {
      progress(r);
      if (r.index === null) return;
      items[r.index].dataset.d = r.decision;
      if (shown(items[r.index])) select(r.index);
    }, () => {});
  }

  function filter(name) {
    body.dataset.filter = name;
    for (const b of $("filters").children) b.setAttribute("aria-pressed", String(b.dataset.filter === name));
    if (current < 0 || !shown(items[current])) select(step(-1, 1));
  }

  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey || e.target.closest("input, textarea")) return;
    const actions = {
      j: () => select(step(current, 1)),
      k: () => select(step(current, -1)),
      x: () => decide("remove"),
      a: () => decide("keep"),
      u: undo,
    };
    if (actions[e.key]) { e.preventDefault(); actions[e.key](); }
  });
  $("items").addEventListener("click", (e) => {
    const li = e.target.closest("li");
    if (li) select(Number(li.dataset.i));
  });
  $("filters").addEventListener("click", (e) => {
    const b = e.target.closest("button");
    if (b) filter(b.dataset.filter);
  });
  $("remove").addEventListener("click", () => decide("remove"));
  $("keep").addEventListener("click", () => decide("keep"));
  $("undo").addEventListener("click", undo);

  // Continue where the teacher stopped: the first item still pending.
  const firstPending = items.findIndex((li) => li.dataset.d === "");
  select(firstPending >= 0 ? firstPending : 0).then(() => { body.dataset.ready = "1"; });
})();
