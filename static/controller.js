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
  document.getElementById("release").addEventListener("click", () => post("/estop/release"));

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

  const source = new EventSource("/live");
  source.onmessage = (ev) => {
    const s = JSON.parse(ev.data);
    status.textContent =
      `${s.status} · mode ${s.mode ?? "-"} · step ${s.step ?? "-"} · episode ` +
      `${s.episode_id ?? "-"} · health ${s.health}` + (s.estop ? " · E-STOP" : "");
    draw(s.skeleton);
    pre.textContent = JSON.stringify(
      { joints: s.joints, command: s.command, timing: s.timing, late_steps: s.late_steps },
      null, 1);
  };
  source.onerror = () => { status.textContent = "disconnected (retrying)"; };
})();
