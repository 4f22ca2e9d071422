// Follow running jobs: the state lives on the server, so a reload shows the same progress.
async function poll() {
  const rows = document.querySelectorAll('#jobs tr[data-job]');
  let active = false;
  for (const row of rows) {
    if (!['queued', 'running'].includes(row.dataset.status)) continue;
    active = true;
    const r = await fetch('/api/bc/jobs/' + row.dataset.job);
    if (!r.ok) continue;
    const j = await r.json();
    row.dataset.status = j.status;
    row.querySelector('.status').textContent =
      j.status + (j.queue_position ? ' (#' + j.queue_position + ' in line)' : '');
    // A screening job has no epochs: its row says what it does instead of "0 / undefined".
    row.querySelector('.progress').textContent = j.params.epochs === undefined
      ? (j.status === 'running' ? 'replaying the streams…' : '—')
      : (j.progress.epoch || 0) + ' / ' + j.params.epochs;
    if (!['queued', 'running'].includes(j.status)) location.reload();
  }
  if (active) setTimeout(poll, 500);
}
const csrf = () => (document.cookie.match(/(?:^|; )csrf_token=([^;]+)/) || [])[1] || '';
// A problem with one field is shown next to it; anything else under the form.
const fieldError = (field, text) => {
  const el = document.querySelector(`[data-error-for="${field}"]`);
  if (!el) return false;
  el.hidden = !text; el.textContent = text || '';
  return true;
};
const clearErrors = () => {
  for (const el of document.querySelectorAll('[data-error-for]')) { el.hidden = true; el.textContent = ''; }
  document.getElementById('train-error').hidden = true;
};
const showError = async (r) => {
  const err = await r.json().catch(() => ({detail: r.statusText}));
  const field = (e) => (e.loc || []).find((x) => typeof x === 'string' && x !== 'body') || '';
  const errs = err.errors || [];
  const placed = errs.filter((e) => fieldError(field(e), e.message || e.msg));
  if (errs.length && placed.length === errs.length) return;
  const p = document.getElementById('train-error'); p.hidden = false; p.textContent = err.detail;
};
// "0" or "0,1,2": whole numbers, at least one; else the sentence that says what to give.
function parseSeeds(text) {
  const parts = text.split(',').map((x) => x.trim()).filter((x) => x !== '');
  const bad = parts.find((x) => !/^\d+$/.test(x));
  if (bad !== undefined) return {error: `“${bad}” is not a whole number: give seeds like 0 or 0,1,2.`};
  if (!parts.length) return {error: 'Give at least one seed, e.g. 0 or 0,1,2.'};
  return {seeds: parts.map(Number)};
}
const patchModel = (id, body) => fetch('/api/bc/models/' + id, {method: 'PATCH',
  headers: {'Content-Type': 'application/json', 'X-CSRF-Token': csrf()}, body: JSON.stringify(body)});
document.addEventListener('submit', async (e) => {
  if (!e.target.matches('form.model-edit')) return;
  e.preventDefault();
  const f = e.target;
  const r = await patchModel(f.dataset.model, {name: f.name.value, note: f.note.value});
  if (r.ok) location.reload(); else await showError(r);
});
document.addEventListener('click', async (e) => {
  if (e.target.matches('button.archive')) {
    const r = await patchModel(e.target.dataset.model, {archived: e.target.dataset.archived !== 'true'});
    if (r.ok) location.reload(); else await showError(r);
  } else if (e.target.matches('button.cancel')) {
    await fetch('/api/bc/jobs/' + e.target.dataset.job + '/cancel', {method: 'POST', headers: {'X-CSRF-Token': csrf()}});
  } else if (e.target.matches('button.retry')) {
    // A new job with the same request; it joins the queue (429: too many jobs already).
    const r = await fetch('/api/bc/jobs/' + e.target.dataset.job + '/retry', {method: 'POST', headers: {'X-CSRF-Token': csrf()}});
    if (r.ok) location.reload(); else await showError(r);
  }
});
poll();

// One request id per page render: a double click (or a resend) gets the first job back.
let sending = false;
document.getElementById('train').addEventListener('submit', async (e) => {
  e.preventDefault();
  const f = e.target;
  const button = f.querySelector('button[type=submit]');
  if (sending) return;
  clearErrors();
  const seeds = parseSeeds(f.seeds.value);
  if (seeds.error) { fieldError('seeds', seeds.error); f.seeds.focus(); return; }
  const body = {study_id: Number(f.study_id.value), epochs: Number(f.epochs.value),
    datasets: ['natural', 'guided'].filter((d) => f[d].checked),
    seeds: seeds.seeds, client_request_id: f.dataset.requestId};
  sending = true; button.disabled = true;
  try {
    const r = await fetch('/api/bc/jobs', {method: 'POST', headers: {'Content-Type': 'application/json', 'X-CSRF-Token': csrf()}, body: JSON.stringify(body)});
    if (r.ok) { location.reload(); return; }
    await showError(r);
  } finally { sending = false; button.disabled = false; }
});
