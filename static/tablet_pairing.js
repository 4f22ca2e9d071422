// The session page's tablet block: the live link and its QR code (shown again after a reload:
// the server rebuilds the link from its secret key), and an indicator fed by the tablet's polls
// ("tablet connected", "last seen N s ago", "answered N s ago"). A link on a loopback address
// (the server answers only this machine) gets a warning: no tablet could open it.
(() => {
  const box = document.getElementById('tablet');
  const sid = box.dataset.session;
  const $ = (id) => document.getElementById(id);
  const csrf = () => (document.cookie.match(/(?:^|; )csrf_token=([^;]+)/) || [])[1] || '';
  let shown = null;  // the url on screen

  async function call(method, path) {
    const r = await fetch(path, {method, headers: {'X-CSRF-Token': csrf()}, cache: 'no-store'});
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.detail || r.statusText);
    return data;
  }
  const loopbackNote = document.createElement('p');
  loopbackNote.id = 'tablet-loopback'; loopbackNote.className = 'note'; loopbackNote.hidden = true;
  loopbackNote.setAttribute('role', 'alert');
  loopbackNote.textContent = 'A tablet on another device cannot open this link; serve on the lab '
    + 'network (see README: Running a study in your lab)';
  $('tablet-link').after(loopbackNote);
  function showLink(url, qr, loopback) {
    if (url === shown) return;
    shown = url;
    const link = $('tablet-link');
    link.textContent = '';
    if (url) {
      const a = document.createElement('a');
      a.id = 'tablet-url'; a.href = url; a.textContent = url;
      link.appendChild(a);
    }
    loopbackNote.hidden = !(url && loopback);
    $('qr').innerHTML = qr || '';
  }
  function fail(e) {
    const p = document.getElementById('error');
    if (p) { p.hidden = false; p.textContent = String(e.message || e); }
  }
  async function status() {
    try {
      const st = await call('GET', `/api/sessions/${sid}/tablet`);
      $('tablet-indicator').textContent = st.indicator;
      $('tablet-indicator').dataset.connected = String(!!st.connected);
      showLink(st.url, st.qr_svg, st.loopback);
    } catch (e) { $('tablet-indicator').textContent = `tablet status unavailable: ${e.message || e}`; }
  }
  $('pair').addEventListener('click', async () => {
    if (shown && !confirm('Pair again? The tablet using the current link is cut off and must open the new one.')) return;
    try { const p = await call('POST', `/api/sessions/${sid}/tablet`); showLink(p.url, p.qr_svg, p.loopback); status(); }
    catch (e) { fail(e); }
  });
  $('unpair').addEventListener('click', async () => {
    try { await call('DELETE', `/api/sessions/${sid}/tablet`); showLink(null, ''); $('tablet-link').textContent = 'revoked'; status(); }
    catch (e) { fail(e); }
  });
  setInterval(status, 1500);
  status();
})();
