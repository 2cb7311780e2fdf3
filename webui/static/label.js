// The labelling page: consent -> demographics (optional) -> pairs -> thank-you. Plain JS, no libraries.
(() => {
  "use strict";
  const app = document.getElementById("app");
  const experiment = app.dataset.experiment;
  const target = Number(app.dataset.target);
  const api = (path) => `/api/v1${path}`;
  const $ = (id) => document.getElementById(id);
  const screens = ["consent", "demographics", "label", "wait", "thanks"];
  let current = null;        // the leased query being shown
  let shownAt = 0;           // when its images finished loading
  let leaseTimer = null;
  let waitDelay = 2000;      // polling backoff when no query is waiting
  let done = 0;
  let busy = false;
  let thanked = false;

  function show(name) {
    for (const s of screens) $(`screen-${s}`).hidden = s !== name;
  }
  function status(text) { $("status").textContent = text || ""; }
  function progress() { $("progress").textContent = `${Math.min(done, target)} / ${target} answered`; }
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

  async function request(method, path, body) {
    const options = { method, headers: {}, credentials: "same-origin" };
    if (body !== undefined) {
      options.headers["Content-Type"] = "application/json";
      options.body = JSON.stringify(body);
    }
    return fetch(api(path), options);
  }

  // Retries network failures with backoff; HTTP answers (even errors) are returned to the caller.
  async function withRetry(fn) {
    let delay = 500;
    for (;;) {
      try { return await fn(); } catch (err) {
        status("Connection problem, retrying…");
        await sleep(delay);
        delay = Math.min(delay * 2, 8000);
      }
    }
  }

  async function ensureSession() {
    const me = await withRetry(() => request("GET", "/annotators/me"));
    if (me.ok) return me.json();
    const params = new URLSearchParams(location.search);
    const ids = {};
    for (const [key, name] of [["prolific_pid", "PROLIFIC_PID"], ["study_id", "STUDY_ID"], ["session_id", "SESSION_ID"]]) {
      if (params.get(name)) ids[key] = params.get(name).slice(0, 64);
    }
    await withRetry(() => request("POST", "/annotators", ids));
    return (await withRetry(() => request("GET", "/annotators/me"))).json();
  }

  function loadImage(img, url) {
    return new Promise((resolve, reject) => {
      img.onload = resolve; img.onerror = reject; img.src = url;
    });
  }

  function setState(state) {
    app.dataset.state = state;  // "loading" while the next pair is fetched, "ready" when it can be answered
    $("screen-label").classList.toggle("loading", state !== "ready");
  }

  async function next() {
    clearTimeout(leaseTimer);
    current = null;
    setState("loading");
    const response = await withRetry(() => request("GET", `/experiments/${encodeURIComponent(experiment)}/queries/next`));
    if (response.status === 204) {
      show("wait");
      $("wait-text").textContent = `The robot is practising. New pictures will appear here by themselves (checking again in ${Math.round(waitDelay / 1000)} s).`;
      status("");
      await sleep(waitDelay);
      waitDelay = Math.min(waitDelay * 1.6, 20000);
      return next();
    }
    if (response.status === 401) { await ensureSession(); return next(); }
    if (!response.ok) { status(`The server said ${response.status}; trying again shortly.`); await sleep(3000); return next(); }
    waitDelay = 2000;
    const query = await response.json();
    done = query.progress.done;
    progress();
    try {
      await Promise.all([loadImage($("img-goal"), query.goal_image_url), loadImage($("img-left"), query.left_image_url),
                         loadImage($("img-right"), query.right_image_url)]);
    } catch (err) { await sleep(1000); return next(); }
    current = query;
    shownAt = performance.now();
    show("label");
    setState("ready");
    status("");
    const ms = new Date(query.lease_expires_at).getTime() - Date.now();
    leaseTimer = setTimeout(() => { status("That one timed out, here is a new one."); next(); }, Math.max(ms - 500, 1000));
  }

  async function answer(choice) {
    if (!current || busy) return;
    busy = true;
    const query = current;
    const responseMs = Math.round(performance.now() - shownAt);
    document.querySelectorAll(".answer").forEach((b) => (b.disabled = true));
    const response = await withRetry(() => request("POST", `/queries/${query.query_id}/label`, { choice, response_ms: responseMs }));
    // 201 stored; 409 means an earlier attempt of this same answer was stored already (a retry after a lost reply)
    if (response.status === 201 || response.status === 409) done += 1;
    else if (response.status === 410) status("That one timed out, here is a new one.");
    else if (response.status === 429) { status("Slow down a little…"); await sleep(3000); }
    document.querySelectorAll(".answer").forEach((b) => (b.disabled = false));
    busy = false;
    progress();
    if (done >= target && !thanked) return thanks();
    return next();
  }

  async function thanks() {
    thanked = true;
    clearTimeout(leaseTimer);
    const me = await (await withRetry(() => request("GET", "/annotators/me"))).json();
    $("thanks-count").textContent = String(done);
    $("completion-code").textContent = me.completion_code || "";
    show("thanks");
  }

  document.querySelectorAll(".answer").forEach((b) => b.addEventListener("click", () => answer(b.dataset.choice)));
  document.addEventListener("keydown", (event) => {
    if ($("screen-label").hidden) return;
    const key = { ArrowLeft: "left", ArrowRight: "right", ArrowDown: "unknown" }[event.key];
    if (key) { event.preventDefault(); answer(key); }
  });
  $("consent-yes").addEventListener("click", async () => { await ensureSession(); show("demographics"); });
  $("demographics-skip").addEventListener("click", () => next());
  $("demographics").addEventListener("submit", async (event) => {
    event.preventDefault();
    const values = {};
    for (const [key, value] of new FormData(event.target).entries()) if (value) values[key] = value;
    await withRetry(() => request("PUT", "/annotators/me/demographics", values));
    next();
  });
  $("go-on").addEventListener("click", () => next());
  show("consent");
})();
