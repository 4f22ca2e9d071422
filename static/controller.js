// Live view of the controller: state over Server-Sent Events, e-stop over POST.
(function () {
  "use strict";
  const status = document.getElementById("status");
  const pre = document.getElementById("state");
  const canvas = document.getElementById("skeleton");
  const ctx = canvas.getContext("2d");

  function post(path) {
    return fetch(path, { method: "POST" }).then((r) => r.json());
  }
  document.getElementById("estop").addEventListener("click", () => post("/estop"));
  // The release names the session the e-stop was pressed during: whoever releases confirms
  // which participant is at the robot (the robot moves again next to them).
  document.getElementById("release").addEventListener("click", async () => {
    const c = await fetch("/estop/session", { cache: "no-store" }).then((r) => r.json()).catch(() => ({}));
    const who = c.describe ? `The e-stop was pressed during ${c.describe}.\n` : "";
    if (!confirm(`${who}Release the emergency stop? The robot moves again: check that nobody is within its reach.`)) return;
    const body = c.session ? { confirm_session_id: c.session.session_id } : {};
    const r = await fetch("/estop/release", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
    });
    if (!r.ok) alert((await r.json().catch(() => ({}))).detail || r.statusText);
  });

  // MediaPipe world frame: x right, y down, metres around the hips; 1 m = 120 px.
  function toPx(p) {
    return [canvas.width / 2 + p[0] * 120, canvas.height / 2 + p[1] * 120];
  }
  function draw(skeleton) {
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!skeleton) {
      ctx.fillText("no pose", 10, 20);
      return;
    }
    const w = toPx(skeleton.wrist);
    const e = toPx(skeleton.elbow);
    ctx.beginPath();
    ctx.moveTo(e[0], e[1]);
    ctx.lineTo(w[0], w[1]);
    ctx.lineWidth = 4;
    ctx.stroke();
    ctx.fillRect(w[0] - 4, w[1] - 4, 8, 8);
  }

  // Numbers for the eye: 3 significant digits, never raw JSON.
  function sig(x) {
    if (x === null || x === undefined || !Number.isFinite(x)) return "-";
    // At most 3 decimals too: a joint at 0.00012 rad reads 0.
    return Math.abs(x) >= 1000 ? String(Math.round(x)) : String(Number(Number(x.toPrecision(3)).toFixed(3)) + 0);
  }
  const list = (xs) => (Array.isArray(xs) ? xs.map(sig).join(", ") : "-");
  function lines(s) {
    const t = s.timing || {};
    const stage = (k) => (t[k] ? `${sig(t[k].p50)} / ${sig(t[k].p99)} ms` : "-");
    const cam = s.browser_camera;
    return [
      `joints (rad): ${list(s.joints)}`,
      `command (rad): ${list(s.command)}`,
      `step time p50 / p99: ${stage("total")} (pose ${stage("pose")}, late ${stage("late")})`,
      `late steps: ${s.late_steps ?? 0} this episode, ${s.late_steps_total ?? 0} since start`,
      `pose: ${s.pose_source ?? "-"}, ${s.pose_ok ? "tracking" : "no pose"}` +
        (cam && cam.last_frame_age_s != null ? `, newest frame ${sig(cam.last_frame_age_s)} s old` : ""),
      s.last_error ? `last loop error: ${s.last_error.trim().split("\n").pop()}` : "",
    ].filter(Boolean).join("\n");
  }

  const source = new EventSource("/live");
  source.onmessage = (ev) => {
    const s = JSON.parse(ev.data);
    status.textContent =
      `${s.status} · mode ${s.mode ?? "-"} · step ${s.step ?? "-"} · episode ` +
      `${s.episode_id ?? "-"} · health ${s.health}` + (s.estop ? " · E-STOP ENGAGED" : "");
    status.className = s.estop ? "estopped" : "";
    draw(s.skeleton);
    pre.textContent = lines(s);
  };
  source.onerror = () => { status.textContent = "disconnected (retrying)"; };
})();
