// The tablet: locked until the experimenter opens a rating; the answer just given can be changed
// until the experimenter moves on (each change is stored as a new row superseding the last).
// Each answer gets its own request id; a retry after a dropped connection resends the same id,
// so the server stores it once. The page also shows a guided trial's instruction, a closing
// screen when the session is over, a banner while the server cannot be reached, and says so in
// words when its link was revoked (the experimenter paired again or unpaired).
const token = document.body.dataset.token;
const $ = (id) => document.getElementById(id);
const SCREENS = ['locked', 'consent', 'instruction', 'form', 'questionnaire', 'q-done', 'saved', 'finished', 'unpaired'];
const POLL_MS = 700;
let screen = 'locked';
let current = null;   // the rating on the form: {episode_id, item, change}
let pending = null;   // {value, client_request_id, episode_id}
let answered = null;  // the answer on the saved screen: {episode_id, item, value}
let failures = 0;
let unpaired = false;

function show(id) { screen = id; for (const s of SCREENS) $(s).hidden = s !== id; }
// This device's own random id, sent with each poll: the session page warns when two devices use
// one link. Kept in localStorage, so a reload on the same tablet stays one device.
const DEVICE = (() => {
  try {
    let id = localStorage.getItem('tablet-device');
    if (!id) { id = newId().slice(0, 32); localStorage.setItem('tablet-device', id); }
    return id;
  } catch (e) { return newId().slice(0, 32); }
})();
function newId() { return (crypto.randomUUID ? crypto.randomUUID() : String(Date.now()) + Math.random()).replace(/[^A-Za-z0-9_-]/g, ''); }
function offline(down) {
  failures = down ? failures + 1 : 0;
  // One lost poll is a blip; two in a row (about 1.5 s) is worth telling the participant.
  $('offline').hidden = failures < 2;
}

function openForm(s, change, value) {
  current = {episode_id: s.episode_id, item: s.item, change};
  if (s.question) $('question').textContent = s.question;
  // The study's own anchors (the page is rendered with the default ones).
  const anchors = s.anchors || {};
  for (const b of document.querySelectorAll('.choice')) {
    const label = anchors[b.dataset.value];
    if (label) b.querySelector('.label').textContent = label;
  }
  for (const b of document.querySelectorAll('.choice')) {
    b.disabled = false; b.setAttribute('aria-checked', String(change && Number(b.dataset.value) === value));
  }
  $('status').textContent = change ? `Your answer is ${value}: tap another number to change it.` : '';
  show('form');
}

function showSaved(s, value, changeable) {
  answered = {episode_id: s.episode_id, item: s.item, question: s.question, value};
  $('saved-value').textContent = value;
  $('change').hidden = !changeable; $('change-note').hidden = !changeable;
  show('saved');
}

async function poll() {
  if (pending || qPending) return;
  let r;
  // A server that accepts but never answers counts as unreachable too.
  const abort = new AbortController();
  const timer = setTimeout(() => abort.abort(), 5000);
  try { r = await fetch(`/api/tablet/${token}/state`, {cache: 'no-store', signal: abort.signal, headers: {'X-Tablet-Device': DEVICE}}); }
  catch (e) { offline(true); return; }
  finally { clearTimeout(timer); }
  if (r.status === 404 || r.status === 410) {
    // Told this link was revoked: it never works again (a new pairing is a new link), so the
    // page stops asking.
    offline(false); unpaired = true; current = null; answered = null; show('unpaired'); return;
  }
  if (!r.ok) { offline(true); return; }
  offline(false);
  let s;
  try { s = await r.json(); } catch (e) { return; }
  if (pending || qPending) return;
  if (s.open && s.questionnaire) { current = null; showItem(s); return; }
  qItem = null; qIndex = null;
  if (s.open) {
    if (screen !== 'form' || !current || current.episode_id !== s.episode_id || current.change) openForm(s, false, null);
    return;
  }
  if (s.answer) {
    // The answer just given may still be changed: keep the form while changing it.
    if (screen === 'form' && current && current.change && current.episode_id === s.episode_id) return;
    if (screen !== 'saved' || !answered || answered.value !== s.answer.value || $('change').hidden) {
      current = null; showSaved(s, s.answer.value, true);
    }
    return;
  }
  current = null; answered = null;
  if (s.finished) { show('finished'); return; }
  if (s.questionnaire_done) { show('q-done'); return; }
  if (s.consent) { $('consent-text').textContent = s.consent; show('consent'); return; }
  if (s.instruction) { $('instruction-text').textContent = s.instruction; show('instruction'); return; }
  if (screen !== 'locked') { show('locked'); }
}

async function send() {
  while (pending) {
    try {
      const r = await fetch(`/api/tablet/${token}/ratings`, {
        method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(pending)});
      $('offline').hidden = true; failures = 0;
      if (r.ok) {
        const body = await r.json();
        const shown = current || {episode_id: pending.episode_id, item: body.item};
        pending = null; current = null;
        showSaved({...shown, question: $('question').textContent}, body.value, true);
        return;
      }
      const err = await r.json().catch(() => ({detail: r.statusText}));
      const detail = r.status === 404 ? 'This tablet was unpaired; ask the experimenter for the new link.' : err.detail;
      if (r.status === 404) { pending = null; current = null; unpaired = true; show('unpaired'); return; }
      const wasChange = current && current.change;
      pending = null;
      if (wasChange) {
        // Too late to change (the experimenter moved on): say so where the participant looks next.
        current = null; $('locked-note').textContent = detail; show('locked');
      } else {
        $('status').textContent = detail;
        for (const b of document.querySelectorAll('.choice')) b.disabled = false;
      }
      return;
    } catch (e) {
      $('status').textContent = 'Connection lost — retrying…';
      offline(true);
      await new Promise((res) => setTimeout(res, 1000));
    }
  }
}

// End-of-session questionnaire: one item per screen, with Back to the previous item (its
// stored answer shown selected). An item answered again while the questionnaire is open
// replaces the earlier answer (a new row superseding it; the same answer tapped again stores
// nothing). After the last item the server closes the questionnaire: the done screen.
let qItem = null;     // the item on screen
let qIndex = null;    // its position in qItems
let qItems = [];
let qAnswers = {};    // item id -> the stored answer
let qPending = null;
function renderItem() {
  qItem = qItems[qIndex];
  const stored = qAnswers[qItem.id];
  $('q-title').textContent = qItem.title;
  $('q-left').textContent = qItem.left; $('q-right').textContent = qItem.right;
  $('q-progress').textContent = `${qIndex + 1} / ${qItems.length}`;
  for (const b of document.querySelectorAll('.q-choice')) { b.disabled = false; b.setAttribute('aria-checked', String(Number(b.dataset.value) === stored)); }
  $('q-status').textContent = stored === undefined ? '' : `Your answer is ${stored}: tap it to keep it, or another number to change it.`;
  $('q-back').hidden = qIndex === 0; $('q-back').disabled = false;
  show('questionnaire');
}
function showItem(s) {
  if (qPending) return;
  qItems = s.questionnaire.flatMap((b) => b.items.map((it) => ({...it, title: b.title, min: b.scale_min, max: b.scale_max})));
  qAnswers = s.answers || Object.fromEntries(s.answered.map((id) => [id, undefined]));
  const first = qItems.findIndex((it) => !(it.id in qAnswers));
  if (first < 0) { show('q-done'); return; }
  // Looking back (or forward again through answered items) stays where it is; else the first
  // item not answered yet.
  const keep = screen === 'questionnaire' && qIndex !== null && qIndex <= first && qItems[qIndex] && qItem && qItems[qIndex].id === qItem.id;
  if (keep) return;
  qIndex = first;
  renderItem();
}
async function sendAnswer() {
  while (qPending) {
    try {
      const r = await fetch(`/api/tablet/${token}/answers`, {method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(qPending)});
      $('offline').hidden = true; failures = 0;
      const body = await r.json().catch(() => ({}));
      if (!r.ok) {
        $('q-status').textContent = body.detail || r.statusText;
        for (const b of document.querySelectorAll('.q-choice')) b.disabled = false;
        qPending = null; return;
      }
      qAnswers[qPending.item] = body.value;
      qPending = null;
      // On to the next item (answered ones show their answer); past the last, the server
      // has closed the questionnaire and the next poll shows the done screen.
      if (qIndex !== null && qIndex + 1 < qItems.length) { qIndex += 1; renderItem(); }
      poll(); return;
    } catch (e) { $('q-status').textContent = 'Connection lost — retrying…'; offline(true); await new Promise((res) => setTimeout(res, 1000)); }
  }
}

document.addEventListener('click', (e) => {
  if (e.target.closest('#change')) {
    if (answered && !pending) openForm(answered, true, answered.value);
    return;
  }
  if (e.target.closest('#q-back')) {
    if (qPending || qIndex === null || qIndex === 0) return;
    qIndex -= 1; renderItem();
    return;
  }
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
  $('locked-note').textContent = '';
  send();
});

async function loop() {
  await poll();
  if (!unpaired) setTimeout(loop, POLL_MS);
}
loop();
