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

  function send(method, path, body) {
    const options = { method, headers: {}, credentials: "same-origin" };
    if (body !== undefined) {
      options.headers["Content-Type"] = "application/json";
      options.body = JSON.stringify(body);
    }
    return fetch(api(path), options);
  }

  // A new session (a new cookie), with the study ids Prolific put in the page's URL.
  function startSession() {
    const params = new URLSearchParams(location.search);
    const ids = {};
    for (const [key, name] of [["prolific_pid", "PROLIFIC_PID"], ["study_id", "STUDY_ID"], ["session_id", "SESSION_ID"]]) {
      if (params.get(name)) ids[key] = params.get(name).slice(0, 64);
    }
    return send("POST", "/annotators", ids);
  }

  // Every call: a 401 (no session yet, or one the server no longer knows, as after a database
  // reset) starts a new session and makes the call once more; a second 401 goes to the caller.
  async function request(method, path, body) {
    const response = await send(method, path, body);
    if (response.status !== 401) return response;
    const started = await startSession();
    if (!started.ok) return response;
    return send(method, path, body);
  }

  function sessionLost() {
    clearTimeout(leaseTimer);
    status("Could not start a session with the server; please reload the page.");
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

  async function ensureSession() {  // this cookie's session, or a new one (request() starts it on a 401)
    const me = await withRetry(() => request("GET", "/annotators/me"));
    if (!me.ok) { sessionLost(); return null; }
    return me.json();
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
    if (response.status === 401) return sessionLost();  // request() started a new session, and that failed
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
    // 201 stored; 409 means an earlier attempt of this same answer was stored already (a retry after a lost reply);
    // 410: the lease expired, or it was the old session's (request() had to start a new one)
    if (response.status === 201 || response.status === 409) done += 1;
    else if (response.status === 410) status("That one timed out, here is a new one.");
    else if (response.status === 401) { busy = false; return sessionLost(); }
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
    const me = await withRetry(() => request("GET", "/annotators/me"));
    $("thanks-count").textContent = String(done);
    $("completion-code").textContent = (me.ok && (await me.json()).completion_code) || "";
    show("thanks");
  }

  document.querySelectorAll(".answer").forEach((b) => b.addEventListener("click", () => answer(b.dataset.choice)));
  document.addEventListener("keydown", (event) => {
    if ($("screen-label").hidden) return;
    const key = { ArrowLeft: "left", ArrowRight: "right", ArrowDown: "unknown" }[event.key];
    if (key) { event.preventDefault(); answer(key); }
  });
  $("consent-yes").addEventListener("click", async () => { if (await ensureSession()) show("demographics"); });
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
