// megcal's pages: each asks the /v1 API with the token kept in this tab's sessionStorage.
// Data is put into the page with textContent only, never as HTML.
"use strict";

(() => {
  const ROLES = ["pipeline", "technician", "admin"];
  const STORE = window.sessionStorage;
  const body = document.body;

  // ---------------------------------------------------------------- helpers

  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attrs)) {
      if (value === null || value === undefined || value === false) continue;
      if (key === "class") node.className = value;
      else if (key === "text") node.textContent = value;
      else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
      else node.setAttribute(key, value === true ? "" : value);
    }
    for (const child of children) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  const $ = (selector) => document.querySelector(selector);
  const dash = "\u2013";
  const mm = (m) => (m === null || m === undefined ? dash : (1e3 * m).toFixed(2));
  const deg = (rad) => (rad === null || rad === undefined ? dash : ((rad * 180) / Math.PI).toFixed(2));
  const milli = (x) => (x === null || x === undefined ? dash : (1e3 * x).toFixed(2));
  const pct = (x) => (x === null || x === undefined ? dash : (100 * x).toFixed(2));
  const um = (m) => (m === null || m === undefined ? dash : (1e6 * m).toFixed(1));
  const num = (x) => (Number.isInteger(x) ? String(x) : Number(x).toPrecision(4));
  // The server keeps and sends UTC; say so on every timestamp.
  const when = (iso) => (iso ? `${iso.replace("T", " ").replace(/\.\d+/, "").replace(/(\+00:00|Z)$/, "")} UTC` : dash);
  // An SI value with the prefix that puts it between 1 and 1000: 12.3 µm, 4.1 fT.
  const PREFIXES = [[1, ""], [1e-3, "m"], [1e-6, "\u00b5"], [1e-9, "n"], [1e-12, "p"], [1e-15, "f"]];
  function si(x, unit) {
    if (x === null || x === undefined) return dash;
    const [scale, prefix] = PREFIXES.find(([f]) => Math.abs(x) >= f) || PREFIXES[PREFIXES.length - 1];
    return `${Number((x / scale).toPrecision(3))} ${prefix}${unit}`;
  }
  const quantity = (x, unit) => (unit === "fraction" ? `${Number((100 * x).toPrecision(3))} %` : unit ? si(x, unit) : num(x));
  const versionLink = (device, v, text = `v${v}`) => el("a", { href: `/devices/${encodeURIComponent(device)}/calibrations/${v}`, text });
  const bytes = (n) => (n < 1e6 ? `${(n / 1e3).toFixed(1)} kB` : `${(n / 1e6).toFixed(1)} MB`);
  const movement = (m) => (m ? `${mm(m.median)} (max ${mm(m.max)})` : dash);

  function say(text) {
    $("#status").textContent = text;
  }

  function fail(error) {
    const box = $("#error");
    box.textContent = error instanceof Error ? error.message : String(error);
    box.hidden = false;
    say("");
  }

  function badge(status) {
    const label = { active: "active", candidate: "candidate", needs_review: "needs review" }[status] || status;
    return el("span", { class: `badge badge-${status}`, text: label });
  }

  // ---------------------------------------------------------------- the token

  const me = {
    get token() { return STORE.getItem("megcal.token"); },
    get name() { return STORE.getItem("megcal.name"); },
    get role() { return STORE.getItem("megcal.role"); },
    allows(needed) { return ROLES.indexOf(this.role) >= ROLES.indexOf(needed); },
    remember(token, who) {
      STORE.setItem("megcal.token", token);
      STORE.setItem("megcal.name", who.name);
      STORE.setItem("megcal.role", who.role);
    },
    forget() { ["megcal.token", "megcal.name", "megcal.role"].forEach((k) => STORE.removeItem(k)); },
  };

  function toSignIn() {
    const next = location.pathname + location.search;
    location.assign(`/?next=${encodeURIComponent(next)}`);
  }

  class ApiError extends Error {
    constructor(status, detail) {
      super(detail);
      this.status = status;
    }
  }

  async function problem(response) {
    try {
      const body = await response.json();
      return new ApiError(response.status, body.detail || body.title || `HTTP ${response.status}`);
    } catch {
      return new ApiError(response.status, `HTTP ${response.status} ${response.statusText}`);
    }
  }

  async function api(path, { method = "GET", json, headers = {}, token = me.token, as = "json" } = {}) {
    const init = { method, headers: { Authorization: `Bearer ${token}`, ...headers } };
    if (json !== undefined) {
      init.body = JSON.stringify(json);
      init.headers["Content-Type"] = "application/json";
    }
    const response = await fetch(path, init);
    if (response.status === 401 && token === me.token) {
      me.forget();
      toSignIn();
      throw new ApiError(401, "the key was refused; sign in again");
    }
    if (!response.ok) throw await problem(response);
    if (as === "response") return response;
    if (as === "blob") return response.blob();
    return response.json();
  }

  function showIdentity() {
    $("#nav").hidden = false;
    $("#whoami").hidden = false;
    $("#who-name").textContent = me.name;
    $("#who-role").textContent = me.role;
    document.querySelectorAll("[data-needs]").forEach((node) => { node.hidden = !me.allows(node.dataset.needs); });
    $("#sign-out").addEventListener("click", () => { me.forget(); location.assign("/"); });
  }

  // ---------------------------------------------------------------- sign in

  // Only a path of this origin: resolved as the browser will resolve it, so that
  // "/\\host" and "/%09/host" (read as "//host") are refused.
  function safeNext() {
    const next = new URLSearchParams(location.search).get("next") || "";
    if (!next.startsWith("/")) return "/devices";
    const url = new URL(next, location.origin);
    return url.origin === location.origin ? url.pathname + url.search + url.hash : "/devices";
  }

  function signInPage() {
    const form = $("#signin-form");
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      const token = $("#token").value.trim();
      $("#error").hidden = true;
      say("Checking the key\u2026");
      try {
        const who = await api("/v1/me", { token });
        me.remember(token, who);
        location.assign(safeNext());
      } catch (error) {
        fail(error.status === 401 ? "That key was not accepted: check that it is whole and not revoked." : error);
        $("#token").focus();
      }
    });
    // bound: the form may be used now (autofocus skipped the field while it was disabled)
    $("#signin-submit").disabled = false;
    $("#token").disabled = false;
    $("#token").focus();
  }

  // ---------------------------------------------------------------- devices

  async function devicesPage() {
    say("Loading the devices\u2026");
    const overview = await api("/v1/reports/devices");
    const tbody = $("#devices tbody");
    for (const d of overview.items) {
      const newest = d.newest_version === null ? dash
        : el("span", {}, versionLink(d.id, d.newest_version), " ", d.newest_status === "needs_review" ? badge("needs_review") : null);
      tbody.append(el("tr", {},
        el("th", { scope: "row" }, el("a", { href: `/devices/${encodeURIComponent(d.id)}`, text: d.id })),
        el("td", { text: d.name || dash }),
        el("td", { text: d.n_channels }),
        el("td", {}, d.active_version === null ? "none" : versionLink(d.id, d.active_version)),
        el("td", { text: when(d.last_cooldown) }),
        el("td", {}, newest)));
    }
    $("#devices").hidden = overview.items.length === 0;
    $("#no-devices").hidden = overview.items.length > 0;
    say(`${overview.items.length} device(s).`);
  }

  // ---------------------------------------------------------------- a device

  async function devicePage() {
    const device = body.dataset.device;
    const base = `/v1/devices/${encodeURIComponent(device)}`;
    say("Loading the history\u2026");
    const history = await api(`${base}/history`);
    let activeEtag = null;
    if (history.active_version !== null) {
      activeEtag = (await api(`${base}/calibrations/active`, { as: "response" })).headers.get("ETag");
    }
    $("#device-summary").replaceChildren(`${history.name || device}: `,
      ...(history.active_version === null ? ["no active version"] : [versionLink(device, history.active_version, `version ${history.active_version}`), " is active"]),
      `; last calibrated cooldown ${history.last_cooldown ? when(history.last_cooldown) : "none yet"}`,
      history.uploading ? "; a newer cooldown is uploading (not calibrated yet)." : ".");

    const timeline = $("#timeline");
    for (const item of history.items) timeline.append(timelineItem(device, history, item));
    if (!history.items.length) timeline.append(el("li", { text: "No calibration version yet." }));
    // The buttons are on the page from here: they answer before the audit and the trend below have loaded.
    const dialog = $("#activate-dialog");
    const form = $("#activate-form");
    let target = null;
    timeline.addEventListener("click", (event) => {
      const button = event.target.closest("button[data-activate]");
      if (!button) return;
      target = Number(button.dataset.activate);
      const rollback = history.active_version !== null && target < history.active_version;
      const verb = rollback ? "Roll back" : "Activate";
      $("#activate-title").textContent = `${verb} to version ${target}`;
      $("#activate-what").textContent = history.active_version === null
        ? `Version ${target} becomes the active calibration of ${device}.`
        : `Version ${target} replaces version ${history.active_version} as the active calibration of ${device}; `
          + "pipelines get it on their next read.";
      $("#activate-submit").textContent = verb;
      $("#activate-error").hidden = true;
      $("#activate-reason").value = "";
      dialog.showModal();
      $("#activate-reason").focus();
    });
    $("#activate-cancel").addEventListener("click", () => dialog.close());
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      const reason = $("#activate-reason").value.trim();
      if (!reason) {
        $("#activate-error").textContent = "Give a reason: it is kept in the audit trail.";
        $("#activate-error").hidden = false;
        $("#activate-reason").focus();
        return;
      }
      $("#activate-submit").disabled = true;
      try {
        const headers = activeEtag ? { "If-Match": activeEtag } : {};
        await api(`${base}/calibrations/${target}/activate`, { method: "POST", json: { reason }, headers });
        dialog.close();
        location.reload();
      } catch (error) {
        $("#activate-error").textContent = error.status === 412
          ? `${error.message} (reload the page to see the current state)` : error.message;
        $("#activate-error").hidden = false;
      } finally {
        $("#activate-submit").disabled = false;
      }
    });

    await Promise.all([auditTable(base), trendView(device, base, history)]);
    say(`${history.items.length} version(s).`);
  }

  function timelineItem(device, history, item) {
    const report = `/devices/${encodeURIComponent(device)}/calibrations/${item.version}`;
    const flags = `${item.n_flagged_channels} sensor(s), ${item.n_flagged_coils} coil(s)`;
    const activations = item.activations.length
      ? el("ul", {}, ...item.activations.map((a) => el("li", {},
          `by ${a.actor} at ${when(a.at)}`, a.reason ? ` \u2014 \u201c${a.reason}\u201d` : "")))
      : el("span", { text: "never" });
    const details = el("dl", { class: "facts" },
      el("dt", { text: "Calibrated" }), el("dd", { text: when(item.created_at) }),
      el("dt", { text: "Session" }), el("dd", { class: "mono", text: item.session }),
      el("dt", { text: "Moved from nominal (mm)" }), el("dd", { text: movement(item.from_nominal) }),
      el("dt", {}, ...(item.before ? ["Moved from ", versionLink(device, item.before), " (mm)"] : ["Moved from the one before"])),
      el("dd", { text: item.before ? movement(item.from_before) : "first version" }),
      el("dt", { text: "Moved sensors" }),
      el("dd", {}, ...(item.before ? [item.moved.length ? `${item.moved.length}: ${item.moved.join(", ")} ` : "none ",
        el("a", { href: `/devices/${encodeURIComponent(device)}/compare?a=${item.before}&b=${item.version}`, text: `compare with v${item.before}` })]
        : [dash])),
      el("dt", { text: "Flagged" }), el("dd", { text: flags }),
      el("dt", { text: "Activated" }), el("dd", {}, activations));
    if (item.reasons.length) {
      // Why it was held back when it was made; once someone activated it by hand, that is history, not its state.
      const label = item.activations.length ? "Held back when calibrated (activated by hand since)" : "Not activated automatically";
      details.append(el("dt", { text: label }), el("dd", { text: item.reasons.join("; ") }));
    }
    const actions = el("p", { class: "buttons" }, el("a", { href: report, text: `Open the report of version ${item.version}` }));
    if (me.allows("admin") && !item.active) {
      const rollback = history.active_version !== null && item.version < history.active_version;
      actions.append(el("button", {
        type: "button", "data-activate": item.version,
        text: rollback ? `Roll back to version ${item.version}` : `Activate version ${item.version}`,
      }));
    }
    return el("li", { class: `version${item.active ? " is-active" : ""}`, value: item.version },
      el("h3", {}, el("a", { href: report, text: `Version ${item.version}` }), " ", badge(item.status)), details, actions);
  }

  const AUDIT_PAGE = 30;

  /** The audit trail, a page at a time; a session's uploads by one person fold into one row ("31 recordings by tech-anna"). */
  async function auditTable(base) {
    const tbody = $("#audit tbody");
    const older = $("#audit-older");
    let cursor = null;
    let fold = null; // the last row, while it is a run of uploads that the next record may extend
    const more = async () => {
      const query = new URLSearchParams({ limit: AUDIT_PAGE, ...(cursor ? { cursor } : {}) });
      const page = await api(`${base}/audit?${query}`);
      for (const r of page.items) {
        if (r.action === "recording.uploaded" && fold && fold.subject === r.subject && fold.actor === r.actor) {
          fold.count += 1;
          fold.when.textContent = `${when(r.at)} – ${fold.newest}`;
          fold.what.textContent = `${fold.count} recordings by ${r.actor}`;
          continue;
        }
        const whenCell = el("td", { text: when(r.at) });
        const what = el("td", { text: r.action === "recording.uploaded" ? `1 recording by ${r.actor}` : r.action });
        tbody.append(el("tr", {}, whenCell, el("td", { text: r.actor }), what,
          el("td", { class: "mono", text: r.subject || dash }), el("td", { class: "wrap", text: r.reason || dash })));
        fold = r.action === "recording.uploaded"
          ? { subject: r.subject, actor: r.actor, count: 1, newest: when(r.at), when: whenCell, what } : null;
      }
      cursor = page.next;
      older.hidden = !cursor;
    };
    older.addEventListener("click", async () => {
      older.disabled = true;
      try { await more(); } catch (error) { fail(error); } finally { older.disabled = false; }
    });
    await more();
  }

  /** The sensors-by-cooldowns view: the drifting sensors named, the most changed listed, the heatmap. */
  async function trendView(device, base, history) {
    const t = await api(`${base}/trend`);
    const drifts = $("#trend-drifts");
    if (t.versions.length < 3) drifts.textContent = "A trend needs at least three versions.";
    else if (!t.drifts.length) drifts.textContent = "No sensor drifts: no run of significant steps going the same way.";
    else {
      drifts.replaceChildren(`Drifting (${t.drifts.length}): `, ...t.drifts.flatMap((d, i) => [i ? "; " : "",
        el("strong", { class: "mono", text: d.name }),
        ` ${mm(d.displacement)} mm from v${d.start} to v${d.end} over ${d.steps} cooldowns (${d.z.toFixed(1)} sd)`]));
    }
    for (const s of t.most_changed) {
      $("#trend-top tbody").append(el("tr", {}, el("th", { scope: "row", class: "mono", text: s.name }),
        el("td", { text: s.z_max.toFixed(1) }), el("td", { text: s.n_moved })));
    }
    const img = $("#trend-svg");
    await new Promise(async (resolve, reject) => {
      img.addEventListener("load", resolve, { once: true });
      img.addEventListener("error", () => reject(new Error("the trend view could not be shown")), { once: true });
      img.src = URL.createObjectURL(await api(t.svg, { as: "blob" }));
    });
    img.alt = `${t.n_sensors} sensors by ${Math.max(t.versions.length - 1, 0)} cooldowns, coloured by each step's z`;
    img.dataset.loaded = "true";
    const versions = history.items.map((i) => i.version);
    if (versions.length >= 2) {
      $("#pick-a").value = versions[1];
      $("#pick-b").value = versions[0];
    }
  }

  // ---------------------------------------------------------------- comparing two versions

  const MOVED_COLUMNS = [
    (c) => mm(c.displacement), (c) => um(c.displacement_sd), (c) => z(c.displacement_z), (c) => milli(c.rotation),
    (c) => z(c.rotation_z), (c) => pct(c.gain_change), (c) => z(c.gain_z),
  ];
  const z = (x) => (x === null || x === undefined ? dash : x.toFixed(1));

  async function comparePage() {
    const device = body.dataset.device;
    const query = new URLSearchParams(location.search);
    const a = query.get("a");
    const b = query.get("b");
    $("#compare-a").value = a || "";
    $("#compare-b").value = b || "";
    if (!a || !b) {
      say("Choose two versions to compare.");
      return;
    }
    say("Comparing…");
    const base = `/v1/devices/${encodeURIComponent(device)}/calibrations/${encodeURIComponent(b)}`;
    const d = await api(`${base}/diff?against=${encodeURIComponent(a)}`);
    const s = d.summary;
    $("#compare-summary").replaceChildren(versionLink(device, d.version, `Version ${d.version}`), " against ",
      versionLink(device, d.against, `version ${d.against}`),
      `: ${s.n_moved} of ${s.n_compared} sensors moved (more than ${d.z_threshold} sd and ${mm(d.floors.position)} mm, `
      + `${milli(d.floors.normal)} mrad or ${pct(d.floors.gain)} % of gain); median displacement ${mm(s.displacement_median)} mm; `
      + `${s.n_excluded} left out.`);
    const moved = d.channels.filter((c) => c.moved).sort((x, y) => Math.max(y.displacement_z || 0, y.rotation_z || 0)
      - Math.max(x.displacement_z || 0, x.rotation_z || 0));
    for (const c of moved) {
      $("#moved tbody").append(el("tr", {}, el("th", { scope: "row", class: "mono", text: c.name }),
        ...MOVED_COLUMNS.map((cell) => el("td", { text: cell(c) }))));
    }
    if (!moved.length) $("#moved tbody").append(el("tr", {}, el("td", { colspan: 8, text: "none" })));
    for (const e of d.excluded) {
      $("#excluded tbody").append(el("tr", {}, el("th", { scope: "row", class: "mono", text: e.name }), el("td", { text: e.reasons.join("; ") })));
    }
    if (!d.excluded.length) $("#excluded tbody").append(el("tr", {}, el("td", { colspan: 2, text: "none" })));
    const plots = $("#compare-plots");
    await Promise.all([["z", "Each sensor's change over its sd (z)"], ["change", "Each sensor's displacement and normal change"]].map(([name, title]) => {
      const img = el("img", { alt: `${title}: loading`, "data-plot": name });
      plots.append(el("figure", { class: "plot" }, img, el("figcaption", { text: title })));
      return loadPlot(img, { name, title, url: `${base}/diff/plots/${name}.svg?against=${encodeURIComponent(a)}` });
    }));
    say(`Compared version ${d.version} with version ${d.against}.`);
  }

  // ---------------------------------------------------------------- a report

  const SENSOR_COLUMNS = [
    ["Sensor", (s) => s.name], ["From nominal (mm)", (s) => mm(s.displacement)],
    ["From previous (mm)", (s) => mm(s.displacement_previous)], ["Normal change (deg)", (s) => deg(s.rotation)],
    ["Gain change (%)", (s) => pct(s.gain_change)], ["Position sd (\u00b5m)", (s) => um(s.position_sd)],
    ["Normal sd (mrad)", (s) => milli(s.normal_sd)], ["Gain sd (%)", (s) => pct(s.gain_sd)],
    ["Flags", (s) => s.flags.join("; ") || dash],
  ];

  async function reportPage() {
    const device = body.dataset.device;
    const version = body.dataset.version;
    say("Loading the report\u2026");
    const report = await api(`/v1/devices/${encodeURIComponent(device)}/calibrations/${version}/report`);
    $("#report-status").append(badge(report.status));
    $("#report-context").replaceChildren(`${report.n_channels} channels, method ${report.method}, calibrated `
      + `${when(report.created_at)} from session ${report.session}; compared with `,
      ...(report.previous ? [versionLink(device, report.previous, `version ${report.previous}`), ", the previous active version."]
        : ["nominal only: no earlier version was ever active."]));
    $("#report-driven").textContent = `Driven ${report.driven}.`;
    const columns = report.previous ? SENSOR_COLUMNS : SENSOR_COLUMNS.filter(([label]) => !label.startsWith("From previous"));

    const fit = $("#fit tbody");
    const rows = [
      ["Residual RMS", si(report.fit.residual_rms, "T")], ["\u03c7\u00b2 per degree of freedom", num(report.fit.chi2_per_dof)],
      ["Iterations", num(report.fit.iterations)], ["Solve time", `${num(report.fit.seconds)} s`],
      ...(report.fit.message ? [["Solver stopped", report.fit.message]] : []),
      ["Moved from nominal (mm)", movement(report.from_nominal)],
      ...(report.previous ? [["Moved from previous (mm)", movement(report.from_previous)],
        ["Sensors moved since the previous", report.moved_from_previous.join(", ") || "none"],
        ["Left out (flagged in either)", report.excluded_from_previous.join(", ") || "none"]] : []),
      ["Normal change from nominal (deg)", `${deg(report.rotation.median)} (max ${deg(report.rotation.max)})`],
    ];
    for (const [label, value] of rows) fit.append(el("tr", {}, el("th", { scope: "row", text: label }), el("td", { text: value })));
    const gates = $("#gates tbody");
    for (const g of report.gates) {
      gates.append(el("tr", { class: g.passed ? "" : "failed" },
        el("th", { scope: "row", text: g.label }), el("td", { text: quantity(g.value, g.unit) }),
        el("td", { text: quantity(g.limit, g.unit) }),
        el("td", { text: g.passed ? "pass" : "FAIL" }), el("td", { text: g.message })));
    }
    $("#worst thead").append(el("tr", {}, ...columns.map(([label]) => el("th", { scope: "col", text: label }))));
    for (const s of report.worst) {
      $("#worst tbody").append(el("tr", { class: s.flags.length ? "failed" : "" },
        ...columns.map(([, cell], i) => el(i === 0 ? "th" : "td", i === 0 ? { scope: "row", text: cell(s) } : { text: cell(s) }))));
    }
    const flagRows = (tbody, items, label) => {
      for (const item of items) tbody.append(el("tr", {}, el("th", { scope: "row", text: label(item) }), el("td", { text: item.flags.join("; ") })));
      if (!items.length) tbody.append(el("tr", {}, el("td", { colspan: 2, text: "none" })));
    };
    flagRows($("#flagged-channels tbody"), report.flagged_channels, (s) => s.name);
    flagRows($("#flagged-coils tbody"), report.flagged_coils, (k) => `coil ${k.index}`);

    $("#download-pdf").addEventListener("click", () => downloadPdf(report, device, version));
    const plots = $("#plots");
    const figures = report.plots.map((plot) => {
      const img = el("img", { alt: `${plot.title}: loading`, "data-plot": plot.name });
      plots.append(el("figure", { class: "plot" }, img, el("figcaption", { text: plot.title })));
      return loadPlot(img, plot);
    });
    await Promise.all(figures);
    say("Report loaded.");
  }

  async function loadPlot(img, plot) {
    const blob = await api(plot.url, { as: "blob" });
    await new Promise((resolve, reject) => {
      img.addEventListener("load", resolve, { once: true });
      img.addEventListener("error", () => reject(new Error(`the figure ${plot.name} could not be shown`)), { once: true });
      img.src = URL.createObjectURL(blob);
    });
    img.alt = `${plot.title}, on two helmet views with colour bars; the tables above list the same numbers`;
    img.dataset.loaded = "true";
  }

  async function downloadPdf(report, device, version) {
    const button = $("#download-pdf");
    button.disabled = true;
    say("Rendering the PDF\u2026");
    try {
      const blob = await api(report.pdf, { as: "blob" });
      const link = el("a", { href: URL.createObjectURL(blob), download: `megcal-${device}-v${version}.pdf`, hidden: true });
      document.body.append(link);
      link.click();
      link.remove();
      say("PDF downloaded.");
    } catch (error) {
      fail(error);
    } finally {
      button.disabled = false;
    }
  }

  // ---------------------------------------------------------------- upload

  // A recording is a coil's (coil_<k>.npy) or, when session.json has blocks, a block's (block_<b>.npy);
  // FIF raw files work the same way. Each is PUT to /v1/sessions/<id>/recordings/<index>.
  function classify(file) {
    const name = file.name;
    if (["device.json", "calibrator.json", "session.json"].includes(name)) return { kind: name.replace(".json", "") };
    const recording = /^(coil|block)_(\d+)\.(npy|fif)$/.exec(name);
    if (recording) return { kind: recording[1], index: Number(recording[2]) };
    return { kind: "ignored" };
  }

  const isRecording = (f) => f.kind === "coil" || f.kind === "block";
  const recordingKey = (kind, index) => `${kind}_${index}`;

  /** The session's blocks: its own, or one per calibrator coil at drive_frequency (null when not yet known). */
  function designOf(session, calibrator) {
    if (!session) return null;
    if (Array.isArray(session.blocks)) return { what: "block", blocks: session.blocks };
    if (!calibrator || !Array.isArray(calibrator.coils)) return null;
    return { what: "coil", blocks: calibrator.coils.map((_, k) => ({ coils: [k], frequencies: [session.drive_frequency] })) };
  }

  const hz = (fs) => fs.map((f) => num(f)).join(", ");
  const blockLabel = (what, b, block) => (what === "block"
    ? `Block ${b}: coil(s) ${block.coils.join(", ")} at ${hz(block.frequencies)} Hz`
    : `Coil ${b} at ${hz(block.frequencies)} Hz`);

  function uploadPage() {
    const form = $("#upload-form");
    if (!me.allows("technician")) {
      form.hidden = true;
      const refused = $("#upload-refused");
      refused.textContent = `Your key has role ${me.role}; uploading needs a technician or admin key.`;
      refused.hidden = false;
      return;
    }
    let files = new Map();
    let shown = 0; // the design shown is the newest choice's, even if an older read finishes last
    const list = $("#file-list");
    const showFiles = () => {
      const tbody = list.querySelector("tbody");
      tbody.replaceChildren();
      const ordered = [...files.values()].sort((a, b) => isRecording(a) - isRecording(b) || (a.index ?? 0) - (b.index ?? 0));
      for (const f of ordered) {
        const what = isRecording(f) ? `recording of ${f.kind} ${f.index}` : f.kind === "ignored" ? "not part of the contract: ignored" : f.kind;
        const bar = isRecording(f)
          ? el("progress", { max: 1, value: 0, [`data-${f.kind}`]: f.index, "aria-label": `upload of ${f.file.name}` }) : "";
        f.bar = bar || null;
        tbody.append(el("tr", {}, el("th", { scope: "row", class: "mono", text: f.file.name }), el("td", { text: what }),
          el("td", { text: bytes(f.file.size) }), el("td", {}, bar)));
      }
      list.hidden = files.size === 0;
    };
    const pick = (what, b, file) => {
      $("#error").hidden = true;
      files.set(recordingKey(what, b), { file, kind: what, index: b });
      showFiles();
      say(`${file.name} is the recording of ${what} ${b}.`);
    };
    const choose = async (chosen) => {
      files = new Map();
      for (const file of chosen) {
        const f = { file, ...classify(file) };
        files.set(isRecording(f) ? recordingKey(f.kind, f.index) : file.name, f);
      }
      showFiles();
      say(`${files.size} file(s) chosen.`);
      const generation = ++shown;
      const design = await readDesign(files);
      if (generation === shown) showDesign(design, files, pick);
    };
    $("#files").addEventListener("change", (e) => choose(e.target.files).catch(fail));
    $("#directory").addEventListener("change", (e) => choose(e.target.files).catch(fail));
    const zone = $("#drop-zone");
    zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
    zone.addEventListener("dragleave", () => zone.classList.remove("over"));
    zone.addEventListener("drop", async (e) => {
      e.preventDefault();
      zone.classList.remove("over");
      await choose(await droppedFiles(e.dataTransfer)).catch(fail);
    });
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      $("#error").hidden = true;
      $("#upload-submit").disabled = true;
      try {
        await uploadSession(files, $("#activate").checked);
      } catch (error) {
        fail(error);
      } finally {
        $("#upload-submit").disabled = false;
      }
    });
  }

  /** The design of the chosen session.json (and calibrator.json, coil by coil), or null while either is unreadable. */
  async function readDesign(files) {
    const json = async (kind) => {
      const entry = [...files.values()].find((f) => f.kind === kind);
      if (!entry) return null;
      try { return JSON.parse(await entry.file.text()); } catch { return null; }
    };
    return designOf(await json("session"), await json("calibrator"));
  }

  /** One file input per block, labelled with its coils and frequencies, showing the file it will send. */
  function showDesign(design, files, pick) {
    const section = $("#design");
    const tbody = section.querySelector("tbody");
    tbody.replaceChildren();
    section.hidden = !design;
    if (!design) return;
    $("#design-caption").textContent = design.what === "block"
      ? `${design.blocks.length} block(s), each one recording driving its coils at once`
      : `Coil by coil: ${design.blocks.length} recordings, one per coil`;
    design.blocks.forEach((block, b) => {
      const id = `${design.what}-file-${b}`;
      const chosen = files.get(recordingKey(design.what, b));
      const shows = el("span", { class: "mono", "data-chosen": b, text: chosen ? chosen.file.name : "none yet" });
      const input = el("input", { id, type: "file", accept: ".npy,.fif", "data-index": b });
      input.addEventListener("change", () => {
        if (!input.files.length) return;
        pick(design.what, b, input.files[0]);
        shows.textContent = input.files[0].name;
      });
      tbody.append(el("tr", {},
        el("th", { scope: "row" }, el("label", { for: id, text: blockLabel(design.what, b, block) })),
        el("td", {}, input), el("td", {}, shows)));
    });
  }

  async function droppedFiles(transfer) {
    // A dropped directory arrives as an entry whose files are read one level deep.
    const out = [];
    const entries = [...transfer.items].map((item) => item.webkitGetAsEntry && item.webkitGetAsEntry()).filter(Boolean);
    if (!entries.some((e) => e.isDirectory)) return [...transfer.files];
    const fileOf = (entry) => new Promise((resolve, reject) => entry.file(resolve, reject));
    for (const entry of entries) {
      if (entry.isFile) out.push(await fileOf(entry));
      else {
        const reader = entry.createReader();
        for (;;) {
          const batch = await new Promise((resolve, reject) => reader.readEntries(resolve, reject));
          if (!batch.length) break;
          for (const child of batch) if (child.isFile) out.push(await fileOf(child));
        }
      }
    }
    return out;
  }

  async function readJson(files, kind) {
    const entry = [...files.values()].find((f) => f.kind === kind);
    if (!entry) throw new Error(`${kind}.json is missing: choose every file of the session directory`);
    try {
      return JSON.parse(await entry.file.text());
    } catch {
      throw new Error(`${kind}.json is not valid JSON`);
    }
  }

  async function uploadSession(files, activate) {
    const device = await readJson(files, "device");
    const calibrator = await readJson(files, "calibrator");
    const session = await readJson(files, "session");
    if (session.device !== device.id) throw new Error(`session.json names device ${session.device}; device.json is ${device.id}`);
    const { what, blocks } = designOf(session, calibrator);
    const recordings = blocks.map((_, b) => files.get(recordingKey(what, b)));
    const missing = [...blocks.keys()].filter((b) => !recordings[b]);
    if (missing.length) {
      throw new Error(`recordings missing for ${what}(s) ${missing.join(", ")}: expected ${what}_<${what[0]}>.npy `
        + `for ${what[0]} = 0..${blocks.length - 1}, or pick each one's file under the session's design`);
    }

    say("Registering the calibrator, the device and the session\u2026");
    await api("/v1/calibrators", { method: "POST", json: calibrator });
    await api("/v1/devices", { method: "POST", json: device });
    const { device: _device, ...rest } = session;
    const created = await api(`/v1/devices/${encodeURIComponent(device.id)}/sessions`, { method: "POST", json: { ...rest, activate } });
    for (const [i, c] of recordings.entries()) {
      say(`Uploading ${c.file.name} (${i + 1} of ${recordings.length})\u2026`);
      await putRecording(created.id, c);
    }
    say("Every recording is in; queueing the calibration\u2026");
    const { job } = await api(`/v1/sessions/${created.id}/calibrate`, { method: "POST" });
    await followJob(job, device.id);
  }

  async function digest(file) {
    if (!(window.crypto && crypto.subtle)) return null;
    const hash = new Uint8Array(await crypto.subtle.digest("SHA-256", await file.arrayBuffer()));
    return `sha-256=:${btoa(String.fromCharCode(...hash))}:`;
  }

  async function putRecording(sessionId, c) {
    const repr = await digest(c.file);
    return new Promise((resolve, reject) => {
      const xhr = new XMLHttpRequest();
      xhr.open("PUT", `/v1/sessions/${encodeURIComponent(sessionId)}/recordings/${c.index}`);
      xhr.setRequestHeader("Authorization", `Bearer ${me.token}`);
      xhr.setRequestHeader("Content-Type", "application/octet-stream");
      if (repr) xhr.setRequestHeader("Repr-Digest", repr);
      xhr.upload.addEventListener("progress", (e) => { if (e.lengthComputable) c.bar.value = e.loaded / e.total; });
      xhr.addEventListener("load", () => {
        if (xhr.status >= 200 && xhr.status < 300) {
          c.bar.value = 1;
          c.bar.dataset.done = "true";
          resolve();
        } else {
          let detail = `HTTP ${xhr.status}`;
          try { detail = JSON.parse(xhr.responseText).detail || detail; } catch { /* not problem+json */ }
          reject(new Error(`${c.file.name}: ${detail}`));
        }
      });
      xhr.addEventListener("error", () => reject(new Error(`${c.file.name}: the upload was interrupted`)));
      xhr.send(c.file);
    });
  }

  async function followJob(jobId, deviceId) {
    const section = $("#job");
    section.hidden = false;
    const stages = [...document.querySelectorAll("#job-stages li")];
    const mark = (stage) => {
      const at = stages.findIndex((li) => li.dataset.stage === stage);
      stages.forEach((li, i) => {
        li.classList.toggle("done", at >= 0 && i < at);
        if (i === at) li.setAttribute("aria-current", "step"); else li.removeAttribute("aria-current");
      });
    };
    for (;;) {
      const job = await api(`/v1/jobs/${encodeURIComponent(jobId)}`);
      $("#job-progress").value = job.progress;
      $("#job-percent").textContent = `${Math.round(100 * job.progress)}%`;
      mark(job.status === "queued" ? "queued" : job.status === "running" ? job.stage || "queued" : "done");
      $("#job-status").textContent = `Job ${job.id}: ${job.status}${job.stage && job.status === "running" ? ` (${job.stage})` : ""}`;
      section.dataset.status = job.status;
      if (!["queued", "running"].includes(job.status)) {
        if (job.status !== "succeeded") throw new Error(`the calibration ${job.status}: ${job.error || "no detail"}`);
        const v = job.calibration.version;
        const device = encodeURIComponent(deviceId);
        const version = await api(`/v1/devices/${device}/calibrations/${v}`);
        $("#job-links").replaceChildren(
          el("a", { href: `/devices/${device}/calibrations/${v}`, id: "report-link", text: `Open the report of version ${v}` }),
          " \u00b7 ", el("a", { href: `/devices/${device}`, text: `Open device ${deviceId}` }));
        showOutcome(version, v);
        say(`Calibrated: version ${v} of ${deviceId}, ${version.status.replace("_", " ")}.`);
        $("#report-link").focus();
        return;
      }
      await new Promise((resolve) => setTimeout(resolve, 400));
    }
  }

  /** The page's last word: what became of the version, in view, with the gates that failed. */
  function showOutcome(version, v) {
    const failed = (version.gates || []).filter((g) => !g.passed).map((g) => g.message);
    const text = {
      active: `Version ${v} is active: every quality gate passed, and pipelines get it on their next read.`,
      needs_review: `Version ${v} needs review, and is not active. Failed: ${failed.join("; ") || (version.reasons || []).join("; ")}.`,
      candidate: `Version ${v} is a candidate: every quality gate passed, and it was not activated, as asked.`,
    }[version.status] || `Version ${v}: ${version.status}.`;
    const outcome = $("#job-outcome");
    outcome.replaceChildren(badge(version.status), " ", text);
    outcome.dataset.status = version.status;
    outcome.hidden = false;
    outcome.scrollIntoView({ block: "center" });
  }

  /** A page whose subject cannot be loaded shows the error alone: no empty tables, no buttons that cannot work. */
  function failPage(error) {
    fail(error);
    let node = $("#error").nextElementSibling;
    for (; node; node = node.nextElementSibling) node.hidden = true;
    $("#report-status")?.replaceChildren();
  }

  // ---------------------------------------------------------------- start

  const pages = { devices: devicesPage, device: devicePage, report: reportPage, upload: uploadPage, compare: comparePage };
  const page = body.dataset.page;
  if (page === "signin") {
    if (me.token) showIdentity();
    signInPage();
  } else if (!me.token) {
    toSignIn();
  } else {
    showIdentity();
    Promise.resolve(pages[page]()).catch(failPage);
  }
})();
