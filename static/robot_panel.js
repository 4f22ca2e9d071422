// The robot's state at a glance, drawn from the controller's live stream (one message per
// ~100 ms): a red banner while the e-stop is engaged, a stick figure of the robot arm and the
// tracked human wrist/elbow, and the loop's numbers rounded to 3 significant digits.
(function () {
  'use strict';
  const sig = (x, n = 3) => (x === null || x === undefined || !Number.isFinite(x)) ? '—'
    : (Math.abs(x) >= 10 ** n ? String(Math.round(x))
      : String(Number(Number(x.toPrecision(n)).toFixed(3)) + 0));  // at most 3 decimals; no -0
  const ARM = {upper: 0.181, fore: 0.15};  // Pepper's right arm, metres (approximate)

  // Pepper's right arm seen from its right side: shoulder pitch 0 points forward, +π/2 down;
  // elbow roll bends the forearm up. An approximation for the eye, not the robot's FK.
  function armPoints(joints) {
    const pitch = joints[0], elbowRoll = joints[3];
    const e = [ARM.upper * Math.cos(pitch), ARM.upper * Math.sin(pitch)];
    const a = pitch - Math.abs(elbowRoll);
    return [[0, 0], e, [e[0] + ARM.fore * Math.cos(a), e[1] + ARM.fore * Math.sin(a)]];
  }

  function line(ctx, pts, color, width) {
    ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = width;
    ctx.beginPath(); ctx.moveTo(pts[0][0], pts[0][1]);
    for (const p of pts.slice(1)) ctx.lineTo(p[0], p[1]);
    ctx.stroke();
    for (const p of pts) { ctx.beginPath(); ctx.arc(p[0], p[1], width, 0, 2 * Math.PI); ctx.fill(); }
  }

  function draw(canvas, s) {
    const ctx = canvas.getContext('2d');
    const w = canvas.width, h = canvas.height, half = w / 2;
    ctx.clearRect(0, 0, w, h);
    ctx.font = '12px system-ui, sans-serif'; ctx.fillStyle = '#555';
    ctx.fillText('robot arm (side view)', 8, 16);
    ctx.fillText('human elbow → wrist (front view)', half + 8, 16);
    ctx.strokeStyle = '#ddd'; ctx.beginPath(); ctx.moveTo(half, 0); ctx.lineTo(half, h); ctx.stroke();
    if (Array.isArray(s.joints) && s.joints.length >= 4) {
      const scale = 380, o = [half * 0.35, h * 0.35];
      const pts = armPoints(s.joints).map((p) => [o[0] + p[0] * scale, o[1] + p[1] * scale]);
      line(ctx, pts, s.estop ? '#c00' : '#1565c0', 4);
    } else { ctx.fillStyle = '#999'; ctx.fillText('no joints', 8, 40); }
    const sk = s.skeleton;
    if (sk && sk.wrist && sk.elbow) {
      // MediaPipe world frame: x right, y down, metres around the hips.
      const scale = 220, o = [half + half / 2, h / 2];
      const px = (p) => [o[0] + p[0] * scale, o[1] + p[1] * scale];
      line(ctx, [px(sk.elbow), px(sk.wrist)], '#2e7d32', 4);
    } else { ctx.fillStyle = '#999'; ctx.fillText('no pose', half + 8, 40); }
  }

  // Loop rate from the step counter: steps per second over the last ~2 s of messages.
  function makeRate() {
    const seen = [];
    return (s, now) => {
      if (s.status !== 'running' || typeof s.step !== 'number') { seen.length = 0; return null; }
      seen.push([now, s.step]);
      while (seen.length > 2 && now - seen[0][0] > 2000) seen.shift();
      const [t0, k0] = seen[0], [t1, k1] = seen[seen.length - 1];
      return t1 - t0 >= 300 && k1 > k0 ? (k1 - k0) / ((t1 - t0) / 1000) : null;
    };
  }

  window.RobotPanel = function (root, opts) {
    const o = opts || {};
    const $ = (sel) => root.querySelector(sel);
    const rate = makeRate();
    let lastPose = null, wasEstop = false;
    const state = {total: o.steps || 60};
    const set = (sel, text) => { const el = $(sel); if (el) el.textContent = text; };
    return {
      setTotal(n) { if (n) state.total = n; },
      update(s) {
        const now = performance.now();
        const estop = !!s.estop;
        const banner = document.getElementById(o.banner || 'estop-banner');
        if (banner) banner.hidden = !estop;
        if (wasEstop && !estop && o.onRelease) o.onRelease();
        wasEstop = estop;
        if (s.pose_ok) lastPose = now;
        const hz = rate(s, now);
        const total = (s.status === 'running' && state.total) || state.total;
        set('[data-live=status]', s.status + (estop ? ' · E-STOP' : '') +
          (s.health === 'error' ? ' · loop error (see the controller log)' : ''));
        set('[data-live=step]', typeof s.step === 'number' ? `step ${s.step} / ${total}` : '—');
        set('[data-live=rate]', hz === null ? '—' : `${sig(hz)} Hz`);
        const late = s.late_steps === undefined ? null : s.late_steps;
        set('[data-live=late]', late === null ? '—' :
          `${late} this episode · ${s.late_steps_total ?? 0} since start`);
        const cam = s.browser_camera;
        let age = cam && cam.last_frame_age_s !== null && cam.last_frame_age_s !== undefined
          ? cam.last_frame_age_s : (lastPose === null ? null : (now - lastPose) / 1000);
        if (s.pose_ok && !cam) age = 0;
        set('[data-live=pose]', `${s.pose_source || '—'} · ` +
          (age === null ? 'no pose yet' : (s.pose_ok ? 'tracking' : 'lost') + `, ${sig(age)} s old`));
        const p99 = s.timing && s.timing.total ? s.timing.total.p99 : null;
        set('[data-live=timing]', p99 === null ? '—' : `${sig(p99)} ms (p99 per step)`);
        const canvas = $('canvas');
        if (canvas) draw(canvas, s);
      },
    };
  };
  window.RobotPanel.sig = sig;
})();
