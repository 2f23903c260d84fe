// The replay bar (`gcs replay DIR`): play/pause, speed and a time slider over the recording,
// shown only when GET /api/health says mode = replay. It changes nothing but the playback
// cursor (PUT /api/replay); the views are the live ones, fed by the same snapshots.

import { fmt, showResult } from './ui.js';

const SPEEDS = [0.25, 0.5, 1, 2, 4, 8, 16];

export class ReplayBar {
  /** `onSeek(state)` runs after the cursor jumped (the plots start again from the history). */
  constructor(client, { bar, play, speed, slider, time, source, result }, onSeek) {
    this.client = client;
    this.el = { bar, play, speed, slider, time, source, result };
    this.onSeek = onSeek;
    this.state = null;
    this.dragging = false;
    for (const s of SPEEDS) speed.append(new Option(`${s}×`, String(s)));
    play.addEventListener('click', () => this.put({ playing: !(this.state && this.state.playing) }));
    speed.addEventListener('change', () => this.put({ speed: Number(speed.value) }));
    slider.addEventListener('input', () => { this.dragging = true; this._time(Number(slider.value)); });
    slider.addEventListener('change', () => { this.dragging = false; this.seek(Number(slider.value)); });
  }

  /** Shows the bar with the cursor as the service has it. */
  async start() {
    this.el.bar.hidden = false;
    document.body.dataset.mode = 'replay';
    this._show(await this.client.get('api/replay'));
  }

  /** Seeks to `t_s` seconds after the recording's start. */
  seek(t_s) { return this.put({ t_s }, true); }

  async put(patch, seeked = false) {
    try {
      const state = await this.client.put('api/replay', patch);
      this._show(state);
      showResult(this.el.result, null);
      if (seeked) this.onSeek(state);
      return state;
    } catch (e) {
      showResult(this.el.result, e);
      throw e;
    }
  }

  /** Follows the snapshots' clock (the cursor) unless the slider is held. */
  update(snap) {
    if (!this.state || this.dragging || typeof snap.t_s !== 'number') return;
    this.el.slider.value = String(snap.t_s);
    this._time(snap.t_s);
  }

  _time(t) {
    this.el.time.textContent = `${fmt(t, 1)} / ${fmt(this.state ? this.state.duration_s : NaN, 1)} s`;
  }

  _show(s) {
    this.state = s;
    const { play, speed, slider, source } = this.el;
    play.textContent = s.playing ? 'pause' : 'play';
    play.dataset.playing = String(s.playing);
    if (!SPEEDS.includes(s.speed)) speed.append(new Option(`${s.speed}×`, String(s.speed)));
    speed.value = String(s.speed);
    slider.max = String(s.duration_s);
    if (!this.dragging) slider.value = String(s.t_s);
    source.textContent = `replay of ${s.dir}`;
    source.title = s.read && s.read.law_note ? s.read.law_note : '';
    this._time(s.t_s);
  }
}
