// The browser camera: frames to the controller over a WebSocket, one in flight at a time.
// Protocol and choices: app/controller/browser_camera.py.
(function () {
  "use strict";
  const statusEl = document.getElementById("status");
  const poseEl = document.getElementById("pose");
  const statsEl = document.getElementById("stats");
  const pauseBtn = document.getElementById("pause");
  const video = document.getElementById("video");
  const frame = document.getElementById("frame");
  const fctx = frame.getContext("2d");
  const skel = document.getElementById("skeleton");
  const sctx = skel.getContext("2d");

  // Read by people (the stats box) and by the browser test (window.cameraStats).
  const stats = { sent: 0, acks: 0, ok: 0, noPose: 0, errors: 0, roundTripMs: [], last: null };
  window.cameraStats = stats;

  let config = null;
  let ws = null;
  let paused = false;
  let pendingAck = null; // resolves with the ack of the frame in flight, or null on close
  let cameraReady = null;

  function setStatus(text, bad) {
    statusEl.textContent = text;
    statusEl.className = bad ? "bad" : "";
  }
  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

  pauseBtn.addEventListener("click", () => {
    paused = !paused;
    pauseBtn.textContent = paused ? "Resume" : "Pause";
  });

  function startCamera(cfg) {
    if (cameraReady === null) {
      cameraReady = navigator.mediaDevices
        .getUserMedia({
          audio: false,
          video: { width: { ideal: cfg.width }, height: { ideal: cfg.height } },
        })
        .then((stream) => {
          video.srcObject = stream;
          return video.play();
        });
    }
    return cameraReady;
  }

  function grab(cfg) {
    fctx.drawImage(video, 0, 0, frame.width, frame.height);
    return new Promise((resolve) => frame.toBlob(resolve, "image/jpeg", cfg.jpeg_quality));
  }

  // MediaPipe world frame: x right, y down, metres around the hips; 1 m = 240 px, so an arm
  // within 0.65 m of the hips stays on the canvas.
  function toPx(p) {
    return [skel.width / 2 + p[0] * 240, skel.height / 2 + p[1] * 240];
  }
  function drawSkeleton(ack) {
    sctx.clearRect(0, 0, skel.width, skel.height);
    sctx.fillStyle = "#999";
    sctx.fillRect(skel.width / 2 - 3, skel.height / 2 - 3, 6, 6); // hips (origin)
    if (!ack || !ack.ok) {
      sctx.fillStyle = "#c00";
      sctx.fillText("no pose", 10, 20);
      return;
    }
    const w = toPx(ack.wrist);
    const e = toPx(ack.elbow);
    sctx.strokeStyle = "#06c";
    sctx.lineWidth = 4;
    sctx.beginPath();
    sctx.moveTo(e[0], e[1]);
    sctx.lineTo(w[0], w[1]);
    sctx.stroke();
    sctx.fillStyle = "#06c";
    sctx.fillRect(w[0] - 5, w[1] - 5, 10, 10);
    sctx.fillStyle = "#000";
    sctx.fillText("right wrist", w[0] + 8, w[1]);
    sctx.fillText("elbow", e[0] + 8, e[1]);
  }

  function median(values) {
    if (!values.length) return null;
    const s = [...values].sort((a, b) => a - b);
    return s[Math.floor(s.length / 2)];
  }

  function onAck(ack, roundTripMs) {
    stats.acks += 1;
    stats.last = ack;
    stats.roundTripMs.push(roundTripMs);
    if (stats.roundTripMs.length > 200) stats.roundTripMs.shift();
    if (ack.error) stats.errors += 1;
    else if (ack.ok) stats.ok += 1;
    else stats.noPose += 1;
    poseEl.textContent = ack.ok ? "pose" : ack.error ? `frame refused: ${ack.error}` : "no pose";
    poseEl.className = ack.ok ? "ok" : "none";
    drawSkeleton(ack);
    document.body.dataset.acksOk = String(stats.ok);
    const rtt = median(stats.roundTripMs);
    statsEl.textContent =
      `frames sent ${stats.sent} · acks ${stats.acks} · pose ${stats.ok} · no pose ` +
      `${stats.noPose} · refused ${stats.errors}\n` +
      `round trip median ${rtt === null ? "-" : rtt.toFixed(1)} ms · server ` +
      `${ack.latency_ms === undefined ? "-" : ack.latency_ms.toFixed(1)} ms`;
  }

  // Send a frame every period, never a second one before the first one's ack.
  async function pump(socket, cfg) {
    while (socket.readyState === WebSocket.OPEN) {
      const t0 = performance.now();
      if (!paused && video.readyState >= 2) {
        const blob = await grab(cfg);
        if (blob && socket.readyState === WebSocket.OPEN) {
          const acked = new Promise((resolve) => { pendingAck = resolve; });
          socket.send(blob);
          stats.sent += 1;
          const ack = await acked;
          if (ack === null) return;
          onAck(ack, performance.now() - t0);
        }
      }
      await sleep(Math.max(0, cfg.period_s * 1000 - (performance.now() - t0)));
    }
  }

  function connect() {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    const socket = new WebSocket(scheme + location.host + "/camera/ws");
    ws = socket;
    socket.onmessage = (ev) => {
      const msg = JSON.parse(ev.data);
      if (msg.hello) {
        config = msg.hello;
        startCamera(config)
          .then(() => {
            setStatus(`streaming ${config.width}×${config.height} every ${config.period_s} s`);
            return pump(socket, config);
          })
          .catch((err) => setStatus(`camera unavailable: ${err.name || err}`, true));
      } else if (pendingAck) {
        const resolve = pendingAck;
        pendingAck = null;
        resolve(msg);
      }
    };
    socket.onclose = (ev) => {
      if (pendingAck) {
        pendingAck(null);
        pendingAck = null;
      }
      if (ws !== socket) return;
      if (ev.code === 4001 || ev.code === 1008) {
        // Another page is the camera now, or this controller takes no browser frames.
        setStatus(`stopped: ${ev.reason || ev.code}`, true);
        return;
      }
      setStatus("disconnected from the controller (retrying)", true);
      setTimeout(connect, 1000);
    };
  }

  if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    setStatus("this page needs a secure context (http://127.0.0.1, localhost or https)", true);
  } else {
    drawSkeleton(null);
    connect();
  }
})();
