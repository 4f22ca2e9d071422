// The tablet: locked until the experimenter opens a rating; one answer per opened rating.
// Each answer gets its own request id; a retry after a dropped connection resends the same id,
// so the server stores it once.
const token = document.body.dataset.token;
const $ = (id) => document.getElementById(id);
let current = null;   // {episode_id, item}
let pending = null;   // {value, client_request_id, episode_id}

function show(id) { for (const s of ['locked', 'form', 'questionnaire', 'saved']) $(s).hidden = s !== id; }
function newId() { return (crypto.randomUUID ? crypto.randomUUID() : String(Date.now()) + Math.random()).replace(/[^A-Za-z0-9_-]/g, ''); }

async function poll() {
  if (pending) return;
  try {
    const r = await fetch(`/api/tablet/${token}/state`, {cache: 'no-store'});
    if (!r.ok) { $('status').textContent = 'This tablet is not paired (ask the experimenter).'; return; }
    const s = await r.json();
    if (s.open && s.questionnaire) { showItem(s); return; }
    if (s.open && (!current || current.episode_id !== s.episode_id)) {
      current = s; $('question').textContent = s.question;
      for (const b of document.querySelectorAll('.choice')) { b.disabled = false; b.setAttribute('aria-checked', 'false'); }
      $('status').textContent = ''; show('form');
    } else if (!s.open && !pending && !qPending && ($('form').hidden === false || $('questionnaire').hidden === false)) {
      current = null; qItem = null; show('locked');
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

// End-of-session questionnaire: one item per screen, each answer stored once.
let qItem = null;
let qPending = null;
function showItem(s) {
  if (qPending) return;
  const items = s.questionnaire.flatMap((b) => b.items.map((it) => ({...it, title: b.title, min: b.scale_min, max: b.scale_max})));
  const todo = items.filter((it) => !s.answered.includes(it.id));
  if (!todo.length) { show('locked'); return; }
  if (qItem && qItem.id === todo[0].id) return;
  qItem = todo[0];
  $('q-title').textContent = qItem.title;
  $('q-left').textContent = qItem.left; $('q-right').textContent = qItem.right;
  $('q-progress').textContent = `${items.length - todo.length + 1} / ${items.length}`;
  for (const b of document.querySelectorAll('.q-choice')) { b.disabled = false; b.setAttribute('aria-checked', 'false'); }
  $('q-status').textContent = ''; show('questionnaire');
}
async function sendAnswer() {
  while (qPending) {
    try {
      const r = await fetch(`/api/tablet/${token}/answers`, {method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(qPending)});
      const body = await r.json().catch(() => ({}));
      if (!r.ok) $('q-status').textContent = body.detail || r.statusText;
      qPending = null; qItem = null; poll(); return;
    } catch (e) { $('q-status').textContent = 'Connection lost — retrying…'; await new Promise((res) => setTimeout(res, 1000)); }
  }
}

document.addEventListener('click', (e) => {
  const q = e.target.closest('.q-choice');
  if (q) {
    if (!qItem || qPending) return;
    for (const o of document.querySelectorAll('.q-choice')) { o.disabled = true; o.setAttribute('aria-checked', String(o === q)); }
    qPending = {item: qItem.id, value: Number(q.dataset.value), client_request_id: newId()};
    $('q-status').textContent = 'Saving…';
    sendAnswer();
    return;
  }
  const b = e.target.closest('.choice');
  if (!b || !current || pending) return;   // a second tap while saving does nothing
  for (const o of document.querySelectorAll('.choice')) { o.disabled = true; o.setAttribute('aria-checked', String(o === b)); }
  pending = {value: Number(b.dataset.value), client_request_id: newId(), episode_id: current.episode_id};
  $('status').textContent = 'Saving…';
  send();
});
setInterval(poll, 700);
poll();
