// The admin dashboard: polls the admin API and fills the page. Every value goes in as text, never HTML.
(() => {
  "use strict";
  const $ = (id) => document.getElementById(id);
  const text = (el, value) => { el.textContent = value === null || value === undefined ? "-" : String(value); return el; };
  const cell = (value) => text(document.createElement("td"), value);
  const pct = (x) => (x === null || x === undefined ? "-" : `${Math.round(100 * x)}%`);
  const LABELS = { country: "Country of residence", nationality: "Nationality", gender: "Gender",
                   age_group: "Age group", education: "Education", ethnicity: "Ethnicity" };

  function chart(points) {
    const svg = $("per-hour");
    svg.replaceChildren();
    const max = Math.max(1, ...points.map((p) => p.count));
    const w = 480 / points.length;
    points.forEach((p, i) => {
      const h = (100 * p.count) / max;
      const bar = document.createElementNS("http://www.w3.org/2000/svg", "rect");
      bar.setAttribute("x", String(i * w + 1)); bar.setAttribute("width", String(w - 2));
      bar.setAttribute("y", String(117 - h)); bar.setAttribute("height", String(Math.max(h, 0.5)));
      bar.setAttribute("fill", "#2864dc");
      const title = document.createElementNS("http://www.w3.org/2000/svg", "title");
      title.textContent = `${p.hour}: ${p.count}`;
      bar.appendChild(title);
      svg.appendChild(bar);
    });
    const label = document.createElementNS("http://www.w3.org/2000/svg", "text");
    label.setAttribute("x", "3"); label.setAttribute("y", "11"); label.setAttribute("font-size", "9");
    label.textContent = `max ${max}/h`;
    svg.appendChild(label);
  }

  async function refresh() {
    const [statsResponse, demoResponse] = await Promise.all([fetch("/api/v1/admin/stats"), fetch("/api/v1/admin/demographics")]);
    if (statsResponse.status === 401 || statsResponse.status === 403) { location.href = "/admin/login"; return; }
    const stats = await statsResponse.json();
    const demo = await demoResponse.json();
    text($("labels-total"), stats.labels.total);
    for (const c of ["left", "right", "unknown"]) text($(`labels-${c}`), stats.labels.by_choice[c]);
    text($("annotators-total"), stats.annotators.total);
    text($("annotators-active"), stats.annotators.active_now);
    text($("labels-undelivered"), stats.outbox.undelivered);
    $("undelivered-tile").classList.toggle("alert", stats.outbox.undelivered > 0);
    chart(stats.labels.per_hour);
    $("experiments").replaceChildren(...stats.experiments.map((e) => {
      const tr = document.createElement("tr");
      const links = document.createElement("td");
      for (const fmt of ["csv", "jsonl"]) {
        const a = document.createElement("a");
        a.href = `/api/v1/admin/experiments/${encodeURIComponent(e.name)}/labels.${fmt}`;
        a.textContent = fmt.toUpperCase(); a.className = "export";
        links.appendChild(a);
      }
      tr.append(cell(e.name), cell(e.env), cell(e.queue_depth), cell(e.labels), links);
      return tr;
    }));
    $("annotators").replaceChildren(...stats.per_annotator.map((a) => {
      const tr = document.createElement("tr");
      tr.append(cell(a.annotator_id.slice(0, 8)), cell(a.labels), cell(pct(a.skip_rate)),
                cell(a.median_response_ms === null ? "-" : `${(a.median_response_ms / 1000).toFixed(1)} s`),
                cell(pct(a.oracle_agreement)), cell(pct(a.estimated_reliability)));
      return tr;
    }));
    $("demographics").replaceChildren(...Object.entries(demo.tables).map(([field, rows]) => {
      const box = document.createElement("div");
      const h = document.createElement("h3"); h.textContent = LABELS[field] || field;
      const table = document.createElement("table");
      for (const r of rows) {
        const tr = document.createElement("tr");
        tr.append(cell(r.value), cell(r.count), cell(`${r.percent}%`));
        table.appendChild(tr);
      }
      box.append(h, table);
      return box;
    }));
    for (const img of document.querySelectorAll("img.plot")) img.src = `${img.dataset.src}?t=${Date.now()}`;
    text($("updated"), new Date(stats.generated_at).toLocaleTimeString());
  }

  const loop = async () => { try { await refresh(); } catch (err) { text($("updated"), "offline, retrying"); } setTimeout(loop, 3000); };
  loop();
})();
