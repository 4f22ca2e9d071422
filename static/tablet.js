// The tablet: locked until the experimenter opens a rating; one answer per opened rating.
// Each answer gets its own request id; a retry after a dropped connection resends the same id,
// so the server stores it once.
const token = document.body.dataset.token;
const $ = (id) => document.getElementById(id);
let current = null;   // {episode_id, item}
let pending = null;   // {value, client_request_id, episode_id}

function show(id) { for (const s of ['locked', 'form', 'saved']) $(s).hidden = s !== id; }
function newId() { return (crypto.randomUUID ? crypto.randomUUID() : String(Date.now()) + Math.random()).replace(/[^A-Za-z0-9_-]/g, ''); }

async function poll() {
  if (pending) return;
  try {
    const r = await fetch(`/api/tablet/${token}/state`, {cache: 'no-store'});
    if (!r.ok) { $('status').textContent = 'This tablet is not paired (ask the experimenter).'; return; }
    const s = await r.json();
    if (s.open && (!current || current.episode_id !== s.episode_id)) {
      current = s; $('question').textContent = s.question;
      for (const b of document.querySelectorAll('.choice')) { b.disabled = false; b.setAttribute('aria-checked', 'false'); }
      $('status').textContent = ''; show('form');
    } else if (!s.open && !pending && $('form').hidden === false) {
      current = null; show('locked');
    }
  } catch (e) { /* offline: try again on the next tick */ }
}

async function send() {
  while (pending) {
    try {
      const r = await fetch(`/api/tablet/${token}/ratings`, {
        method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(pending)});
      if (r.ok) {
        const body = await r.json();
        $('saved-value').textContent = body.value; pending = null; current = null; show('saved');
        setTimeout(() => { if (!current) show('locked'); }, 4000);
        return;
      }
      const err = await r.json().catch(() => ({detail: r.statusText}));
      $('status').textContent = err.detail; pending = null;
      for (const b of document.querySelectorAll('.choice')) b.disabled = false;
      return;
    } catch (e) {
      $('status').textContent = 'Connection lost — retrying…';
      await new Promise((res) => setTimeout(res, 1000));
    }
  }
}

document.addEventListener('click', (e) => {
  const b = e.target.closest('.choice');
  if (!b || !current || pending) return;   // a second tap while saving does nothing
  for (const o of document.querySelectorAll('.choice')) { o.disabled = true; o.setAttribute('aria-checked', String(o === b)); }
  pending = {value: Number(b.dataset.value), client_request_id: newId(), episode_id: current.episode_id};
  $('status').textContent = 'Saving…';
  send();
});
setInterval(poll, 700);
poll();
