// The session runner: the server derives the current step from what is recorded, so this page
// only shows that step and sends the experimenter's actions; a reload shows the same state.
const root = document.getElementById('runner');
const sid = root.dataset.session;
const csrf = () => (document.cookie.match(/(?:^|; )csrf_token=([^;]+)/) || [])[1] || '';
let view = null;

async function api(method, path, body) {
  const r = await fetch(path, {method, headers: {'Content-Type': 'application/json', 'X-CSRF-Token': csrf()},
    body: body === undefined ? undefined : JSON.stringify(body)});
  const data = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(data.detail || r.statusText);
  return data;
}
// A reason the server records (redo, skip, end early, finishing without the questionnaire):
// asked again while the answer is empty or blank; null when the experimenter cancels.
function askReason(question) {
  let hint = '';
  for (;;) {
    const r = prompt(hint + question);
    if (r === null) return null;
    if (r.trim()) return r.trim();
    hint = 'A reason is needed (it is recorded). ';
  }
}
function showError(e) { const p = document.getElementById('error'); p.hidden = !e; p.textContent = e ? String(e.message || e) : ''; }

function render(v) {
  view = v;
  document.getElementById('status').textContent = v.status;
  // A skipped trial is finished but not done (it has no recording): counted apart.
  document.getElementById('progress').textContent = `${v.progress.completed} done, ${v.progress.skipped} skipped of ${v.progress.total} trials`;
  // While an episode of the trial is being recorded the heading says so (not "record again").
  const recording = v.step.recording_episode_id !== null && v.step.recording_episode_id !== undefined;
  document.getElementById('step-kind').textContent = recording ? 'recording' : v.step.kind;
  document.getElementById('step-message').textContent = v.message;
  const t = v.step.trial;
  document.getElementById('instructions').innerHTML = t ?
    `<p><b>Experimenter:</b> ${t.experimenter_instructions}</p><p><b>Participant:</b> ${t.participant_instructions}</p>` : '';
  const k = v.step.kind;
  const show = {consent: k === 'consent', record: ['instructions', 'record'].includes(k) && !recording, stop: true,
    open_rating: k === 'rating', open_questionnaire: k === 'done' && v.questionnaires.length > 0 && v.status !== 'completed', continue_after_break: k === 'break', finish: k === 'done' && v.status !== 'completed',
    pause: !['paused', 'done', 'ended'].includes(k), resume: k === 'paused', redo: !!v.redo_target,
    skip: !!t && !['paused', 'ended'].includes(k), end_early: !['ended'].includes(k) && v.status !== 'completed'};
  for (const b of document.querySelectorAll('[data-act]')) b.hidden = !show[b.dataset.act];
  // Finishing with the questionnaire unanswered needs a reason: say so beside the button.
  const q = v.questionnaire_status || {};
  const qNote = document.getElementById('questionnaire-note');
  qNote.hidden = !(show.finish && q.unanswered);
  qNote.textContent = q.unanswered ? `Not finished yet: ${q.unanswered}. Open it on the tablet, or Finish gives a reason.` : '';
  const consentText = document.getElementById('consent-text');
  if (consentText) consentText.hidden = k !== 'consent';
  const tbody = document.querySelector('#plan tbody');
  tbody.innerHTML = '';
  const esc = (x) => String(x).replace(/[&<>"]/g, (c) => ({'&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;'})[c]);
  for (const s of v.plan.sections) for (const tr of s.trials) {
    const cur = t && t.section_position === tr.section_position && t.trial_position === tr.trial_position;
    const row = v.progress.trials.find((x) => x.section_position === tr.section_position && x.trial_position === tr.trial_position) || {};
    const st = row.status === 'skipped' ? `skipped${row.reason && row.reason !== 'skipped' ? ': ' + esc(row.reason) : ''}` : (row.status || '');
    tbody.insertAdjacentHTML('beforeend', `<tr class="${cur ? 'current' : ''} ${row.status || ''}" data-trial="${s.position}-${tr.trial_position}"><td>${s.position}</td><td>${esc(s.condition)}</td><td>${tr.trial_position}</td><td>${st}</td></tr>`);
  }
}

async function refresh() { try { render(await api('GET', `/api/sessions/${sid}`)); } catch (e) { showError(e); } }

async function act(kind) {
  showError(null);
  const t = view && view.step.trial;
  const key = t ? [t.section_position, t.trial_position] : null;
  try {
    if (kind === 'record') { const r = await api('POST', `/api/sessions/${sid}/record`); panel.setTotal(r.request && r.request.steps); }
    else if (kind === 'stop') { await api('POST', '/api/controller/stop'); }
    else if (kind === 'open_questionnaire') { await api('POST', `/api/sessions/${sid}/open-questionnaire`); }
    else if (kind === 'open_rating') { await api('POST', `/api/sessions/${sid}/open-rating`, {episode_id: view.step.episode_id}); }
    else {
      const body = {kind};
      if (kind === 'consent') body.consent_version = root.dataset.consent;
      if (kind === 'skip') { body.trial = key; body.reason = askReason('Why skip this trial?'); if (!body.reason) return; }
      if (kind === 'redo') { body.episode_id = view.redo_target.episode_id; body.reason = askReason('Why redo? (the old episode is kept, marked excluded)'); if (!body.reason) return; }
      if (kind === 'end_early') { body.reason = askReason('Why end the session early?'); if (!body.reason) return; }
      if (kind === 'finish' && view.questionnaire_status && view.questionnaire_status.unanswered) {
        body.reason = askReason(`${view.questionnaire_status.unanswered}. Why finish the session without it?`);
        if (!body.reason) return;
      }
      if (kind === 'continue_after_break') body.section_position = view.step.section_position;
      render(await api('POST', `/api/sessions/${sid}/actions`, body));
      return;
    }
  } catch (e) { showError(e); }
  refresh();
}
document.addEventListener('click', (e) => { const b = e.target.closest('[data-act]'); if (b) act(b.dataset.act); });
// The page's session goes with the e-stop: the stop belongs to its story even between episodes.
document.getElementById('estop').addEventListener('click', () => api('POST', '/api/controller/estop', {session_id: Number(sid), page: location.pathname})
  .then(() => { document.getElementById('estop-banner').hidden = false; }).catch(showError));
// A release clears what the stop left on screen (its banner, the refusals it caused).
const released = () => { document.getElementById('estop-banner').hidden = true; showError(null); };
// The release names the session the e-stop was pressed during (it may be another page's):
// whoever releases confirms which participant is at the robot, which then moves again.
const dialog = document.getElementById('release-dialog');
let releaseFor = null;
function releaseError(e) { const p = document.getElementById('release-error'); p.hidden = !e; p.textContent = e ? String(e.message || e) : ''; }
document.getElementById('estop-release').addEventListener('click', async () => {
  showError(null); releaseError(null);
  let c;
  try { c = await api('GET', '/api/controller/estop/session'); } catch (e) { showError(e); return; }
  const s = c.session;
  releaseFor = s ? s.session_id : null;
  const text = document.getElementById('release-session');
  const confirmBtn = document.getElementById('release-confirm');
  if (s) {
    text.textContent = `The e-stop was pressed during session ${s.session_id}: participant ${s.participant}, study “${s.study}”` +
      (s.trial ? `, trial ${s.trial}` : '') + ` (by ${s.pressed_by}).` + (String(s.session_id) !== sid ? ' That is not this page\'s session.' : '');
    confirmBtn.textContent = `Release for participant ${s.participant}`;
  } else {
    text.textContent = 'No session is named by the e-stop.';
    confirmBtn.textContent = 'Release';
  }
  dialog.showModal();
});
document.getElementById('release-cancel').addEventListener('click', () => dialog.close());
document.getElementById('release-confirm').addEventListener('click', () => {
  const body = releaseFor === null ? {page: location.pathname} : {confirm_session_id: releaseFor, page: location.pathname};
  api('POST', '/api/controller/estop/release', body)
    .then(() => { dialog.close(); released(); }).catch(releaseError);
});
// The tablet's pairing block (link, QR code, connected indicator): static/tablet_pairing.js.

const panel = window.RobotPanel(document.getElementById('live'), {onRelease: released});
// With the session: the controller out of reach while it runs goes into its timeline.
const live = new EventSource(`/api/controller/live?session_id=${sid}`);
live.onmessage = (m) => {
  let s;
  try { s = JSON.parse(m.data); } catch (e) { return; /* a partial message */ }
  document.getElementById('ctl-status').textContent = `controller: ${s.status}${s.estop ? ' (E-STOP)' : ''}`;
  panel.update(s);
  if (s.status !== (live.last || s.status)) refresh();
  live.last = s.status;
};
live.onerror = () => { document.getElementById('ctl-status').textContent = 'controller: not reachable (retrying)'; };
setInterval(refresh, 1500);
refresh();
