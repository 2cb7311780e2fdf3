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
  let imageFailures = 0;     // pairs in a row whose pictures did not load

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

  // ---- what went wrong, in plain words, in the message area above the screens ----------------
  function notice(text, detail = "", action = null) {
    $("notice-box").classList.add("shown");
    $("notice").textContent = text;
    $("notice-detail").textContent = detail ? `(The server said: ${detail})` : "";
    $("notice-action").hidden = !action;
    if (action) $("notice-action").textContent = action;
  }
  function clearNotice() {
    $("notice-box").classList.remove("shown");
    $("notice").textContent = "";
    $("notice-detail").textContent = "";
    $("notice-action").hidden = true;
  }
  const clicked = (button) => new Promise((resolve) => button.addEventListener("click", resolve, { once: true }));
  async function waitOut(seconds, say) {  // said once, not every second: a screen reader reads each change
    notice(say(seconds));
    await sleep(seconds * 1000);
  }
  async function detailOf(response) {  // the server's machine-readable reason, when it sent one
    try {
      const body = await response.clone().json();
      return typeof body.detail === "string" ? body.detail.slice(0, 300) : "";
    } catch (err) { return ""; }
  }
  function retryAfter(response, fallback) {  // Retry-After in seconds (a number or an HTTP date), 1 to 300
    const value = response.headers.get("Retry-After");
    let seconds = value === null || value.trim() === "" ? NaN : Number(value);
    if (value !== null && Number.isNaN(seconds)) seconds = (Date.parse(value) - Date.now()) / 1000;
    if (!Number.isFinite(seconds)) seconds = fallback;
    return Math.min(Math.max(Math.ceil(seconds), 1), 300);
  }
  // what call() waits out and tries again rather than give to its caller
  const retried = (status) => status === 403 || status === 429 || status >= 500;

  // A 401 (no session yet, or one the server no longer knows, as after a database reset) starts a
  // new session and makes the call once more; a second 401 goes to the caller.
  async function request(method, path, body) {
    const response = await send(method, path, body);
    if (response.status !== 401) return response;
    const started = await startSession();
    if (!started.ok) return retried(started.status) ? started : response;
    return send(method, path, body);
  }

  // Every call to the server. It says what went wrong and tries again where that helps: an
  // unreachable server or a server error (5xx) after 1, 2, 4 ... 30 s; too many requests (429)
  // after the server's Retry-After; a refusal (403: a proxy or filter in the way, or a link from
  // another site) when the annotator clicks "Try again". Every other answer goes to the caller.
  async function call(method, path, body) {
    let failures = 0;
    let limited = 0;
    for (;;) {
      let response = null;
      try { response = await request(method, path, body); } catch (err) { response = null; }
      if (response === null || response.status >= 500) {
        const wait = Math.min(2 ** failures, 30);
        failures += 1;
        const why = response === null ? "" : ` (it answered ${response.status})`;
        await waitOut(wait, (n) => `Cannot reach the server${why}, retrying in ${n} s.`);
      } else if (response.status === 429) {
        const wait = retryAfter(response, Math.min(5 * 2 ** limited, 60));
        limited += 1;
        await waitOut(wait, (n) => `Too many requests, waiting ${n} s before trying again.`);
      } else if (response.status === 403) {
        notice("The server refused this request. This can happen behind a company or school network filter or " +
               "proxy. If you reached this page through a link, please tell the study's organiser.",
               await detailOf(response), "Try again");
        await clicked($("notice-action"));
        notice("Trying again…");
      } else {
        clearNotice();
        return response;
      }
    }
  }

  function sessionLost() {
    clearTimeout(leaseTimer);
    notice("Your session with the server has ended and a new one could not be started. Please reload the " +
           "page; any answers you gave are kept.", "", "Reload the page");
    clicked($("notice-action")).then(() => location.reload());
  }

  async function ensureSession() {  // this cookie's session, or a new one (request() starts it on a 401)
    const me = await call("GET", "/annotators/me");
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
    const response = await call("GET", `/experiments/${encodeURIComponent(experiment)}/queries/next`);
    if (response.status === 204) {
      show("wait");
      $("wait-text").textContent = `The robot is practising. New pictures will appear here by themselves (checking again in ${Math.round(waitDelay / 1000)} s).`;
      status("");
      await sleep(waitDelay);
      waitDelay = Math.min(waitDelay * 1.6, 20000);
      return next();
    }
    if (response.status === 401) return sessionLost();  // request() started a new session, and that failed
    if (!response.ok) {
      notice(`The server could not give a pair of pictures (it answered ${response.status}); trying again in 5 s.`,
             await detailOf(response));
      await sleep(5000);
      return next();
    }
    waitDelay = 2000;
    const query = await response.json();
    done = query.progress.done;
    progress();
    try {
      await Promise.all([loadImage($("img-goal"), query.goal_image_url), loadImage($("img-left"), query.left_image_url),
                         loadImage($("img-right"), query.right_image_url)]);
    } catch (err) {  // a picture did not load: a blocked or broken connection, or an expired picture
      imageFailures += 1;
      const wait = Math.min(2 ** (imageFailures - 1), 30);
      await waitOut(wait, (n) => `The pictures did not load; trying another pair in ${n} s.`);
      return next();
    }
    if (imageFailures) clearNotice();
    imageFailures = 0;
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
    clearTimeout(leaseTimer);  // the answer is on its way; a 410 says if its lease ran out meanwhile
    const query = current;
    const responseMs = Math.round(performance.now() - shownAt);
    document.querySelectorAll(".answer").forEach((b) => (b.disabled = true));
    const response = await call("POST", `/queries/${query.query_id}/label`, { choice, response_ms: responseMs });
    // 201 stored; 409 means an earlier attempt of this same answer was stored already (a retry after a lost reply);
    // 410: the lease expired, or it was the old session's (request() had to start a new one)
    if (response.status === 201 || response.status === 409) done += 1;
    else if (response.status === 410) status("That one timed out, here is a new one.");
    else if (response.status === 401) { busy = false; return sessionLost(); }
    document.querySelectorAll(".answer").forEach((b) => (b.disabled = false));
    busy = false;
    progress();
    if (done >= target && !thanked) return thanks();
    return next();
  }

  async function thanks() {
    thanked = true;
    clearTimeout(leaseTimer);
    const me = await call("GET", "/annotators/me");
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
    const submit = event.submitter || event.target.querySelector("[type=submit]");
    const values = {};
    for (const [key, value] of new FormData(event.target).entries()) if (value) values[key] = value;
    submit.disabled = true;
    const saved = await call("PUT", "/annotators/me/demographics", values);
    submit.disabled = false;
    if ($("screen-demographics").hidden) return;  // "Skip" was clicked meanwhile
    if (saved.ok) return next();
    if (saved.status === 401) return sessionLost();
    notice(`The server did not take these answers (it answered ${saved.status}). You can change them, or Skip.`,
           await detailOf(saved));
  });
  $("go-on").addEventListener("click", () => next());
  show("consent");
})();
