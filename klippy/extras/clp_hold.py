# clp-klipper: hold the G-code queue while the layer just printed is inspected
#
# Copyright (C) 2026 clp-klipper contributors
#
# This file may be distributed under the terms of the GNU GPLv3 license.
#
# Linked into Klipper's klippy/extras/ by clp-klipper's install.sh; enabled by
# the [clp_hold] section (macros/clp.cfg has one; override options in
# printer.cfg). CAPTURE_LAYER (macros/clp.cfg) runs CLP_HOLD after each layer.
#
# CLP_HOLD holds the queue the way M109 waits for a temperature: a loop of
# reactor.pause() inside the command, which keeps the G-code mutex. The print
# stays "printing" (no "Paused" in the UI, no pause notifications) and every
# G-code a UI sends in the meantime waits for the hold to end, so nothing else
# can pause, resume or cancel the print under the controller's feet.
#
# 1. CLP_HOLD calls the remote method "clp_hold_begin" (the [clp_klipper]
#    Moonraker component or `clp agent` registers it) with the hold's id and a
#    fresh token. Nobody registered: no hold, the print goes on.
# 2. The controller answers clp_hold/accept (or declines). No answer within
#    start_timeout: no hold. Only then does the head move (retract, lift).
# 3. The controller submits G-code blocks (clp_hold/run) with the id and
#    token. The endpoint only enqueues; this command's own loop runs each
#    block and answers with its result. An error in a block goes back to the
#    controller and never escapes this command (which would end the print).
# 4. The hold ends on clp_hold/release, on shutdown, on a pause requested by an
#    event (a filament runout), when the controller's connection closes, on the
#    watchdog (no word for watchdog_timeout) and at max_hold. Queued blocks are
#    dropped. The head goes back over the layer end (lifted), down to it,
#    unretracts and restores the G-code state of the layer end, so what runs
#    next (the file, or a PAUSE/CANCEL that waited) starts from the file's own
#    position and modes.
import logging
import os

REMOTE_METHOD = "clp_hold_begin"
SAVED_STATE = "_CLP_HOLD"
IDLE_WAKE = 0.25          # s between checks while the controller works
# Ends that nobody asked for: said as errors on the console.
QUIET_FAILURES = ('watchdog', 'cap', 'controller gone')


class Hold:
    def __init__(self, reactor, hold_id, token, layer, z, file_path):
        self.reactor = reactor
        self.id = hold_id
        self.token = token
        self.layer = layer
        self.z = z
        self.file_path = file_path
        self.started = reactor.monotonic()
        self.last_word = self.started
        self.accepted = None              # None: no answer yet; True / False
        self.decline_reason = ""
        self.conn = None                  # the controller's webhooks connection
        self.active = False               # the head is ours (after accept)
        self.blocks = []                  # [(script, completion)]
        self.end = None                   # (outcome, message) once asked to end
        self.pause_after = False
        self.stay = False                 # released over the wipe's start: the head stays
        self.taken = reactor.completion()  # done once the head is ours (True) or never will be
        self._wake = reactor.completion()

    def wake(self):
        wake, self._wake = self._wake, self.reactor.completion()
        wake.complete(True)

    def wait(self, waketime):
        self._wake.wait(waketime)


class ClpHold:
    def __init__(self, config):
        self.printer = config.get_printer()
        self.reactor = self.printer.get_reactor()
        self.gcode = self.printer.lookup_object('gcode')
        self.watchdog_timeout = config.getfloat(
            'watchdog_timeout', 30., minval=2., maxval=3600.)
        self.start_timeout = config.getfloat(
            'start_timeout', 2., minval=0.5, maxval=60.)
        self.max_hold = config.getfloat(
            'max_hold', 900., minval=10., maxval=7200.)
        self.retract = config.getfloat('retract', 0.8, minval=0., maxval=10.)
        self.retract_speed = config.getfloat('retract_speed', 35., above=0.)
        self.lift = config.getfloat('lift', 1., minval=0., maxval=20.)
        self.z_speed = config.getfloat('z_speed', 10., above=0.)
        self.travel_speed = config.getfloat('travel_speed', 150., above=0.)
        self.enabled = True               # CLP_ENABLE / CLP_DISABLE; the component keeps it
        # False once a controller said goodbye (clp agent stopping): Moonraker keeps the
        # remote method registered for an agent that left, and nobody would answer it
        self.controller = True
        self.current = None
        self.holds = 0
        self.last = {'hold': 0, 'layer': 0, 'outcome': '', 'message': '',
                     'duration': 0.}
        self.counts = {'held': 0, 'skipped': 0, 'no_controller': 0,
                       'declined': 0, 'watchdog': 0, 'cap': 0,
                       'ended_early': 0, 'handed': 0, 'stayed': 0}
        self.extruded = []                # [layer, mm] the extruder moved per hold
        self.said = set()                 # one-per-print console notes
        self.print_key = None
        self.v_sd = self.pause_resume = self.toolhead = None
        self.gcode.register_command('CLP_HOLD', self.cmd_CLP_HOLD,
                                    desc=self.cmd_CLP_HOLD_help)
        self.gcode.register_command('CLP_SET', self.cmd_CLP_SET,
                                    desc=self.cmd_CLP_SET_help)
        webhooks = self.printer.lookup_object('webhooks')
        webhooks.register_endpoint("clp_hold/accept", self._handle_accept)
        webhooks.register_endpoint("clp_hold/run", self._handle_run)
        webhooks.register_endpoint("clp_hold/keepalive",
                                   self._handle_keepalive)
        webhooks.register_endpoint("clp_hold/state", self._handle_state)
        webhooks.register_endpoint("clp_hold/respond", self._handle_respond)
        webhooks.register_endpoint("clp_hold/release", self._handle_release)
        # Outside a hold, for the controller: no G-code script of its own ever shows up in
        # the console history.
        webhooks.register_endpoint("clp_hold/say", self._handle_say)
        webhooks.register_endpoint("clp_hold/set", self._handle_set)
        self.printer.register_event_handler("klippy:connect",
                                            self._handle_connect)
        self.printer.register_event_handler("klippy:shutdown",
                                            self._handle_shutdown)

    def _handle_connect(self):
        self.v_sd = self.printer.lookup_object('virtual_sdcard', None)
        self.pause_resume = self.printer.lookup_object('pause_resume', None)
        self.toolhead = self.printer.lookup_object('toolhead')

    def _handle_shutdown(self):
        if self.current is not None:
            self._end(self.current, 'shutdown', "Klipper shut down")

    # ---- status --------------------------------------------------------
    def get_status(self, eventtime):
        h = self.current
        st = {
            'enabled': self.enabled,
            'controller': self.controller,
            'holding': h is not None and h.active,
            'hold': h.id if h is not None else self.last['hold'],
            'layer': h.layer if h is not None else self.last['layer'],
            'since': (round(eventtime - h.started, 3)
                      if h is not None else 0.),
            'last_outcome': self.last['outcome'],
            'last_message': self.last['message'],
            'last_duration': self.last['duration'],
            'holds': self.holds,
            'watchdog_timeout': self.watchdog_timeout,
            'max_hold': self.max_hold,
            'extruded': list(self.extruded),
        }
        st.update(self.counts)
        return st

    # ---- console --------------------------------------------------------
    def _say(self, msg, error=False):
        if error:
            self.gcode.respond_raw("!! clp: %s" % (msg,))
        else:
            # like RESPOND PREFIX="clp:" in macros/clp.cfg
            self.gcode.respond_raw("clp: %s" % (msg,))
        logging.info("clp_hold: %s", msg)

    def _say_once(self, key, msg, error=False):
        if key not in self.said:
            self.said.add(key)
            self._say(msg, error)

    def _note_print(self, file_path, layer):
        # A new print (another file, or the layer count starting over)
        # may say its one-time notes again.
        key = file_path
        if key != self.print_key or layer <= self.last['layer'] and \
                layer <= 1:
            self.said = set()
        self.print_key = key

    # ---- the command ----------------------------------------------------
    cmd_CLP_HOLD_help = ("clp: hold the print while the controller inspects"
                         " the layer just printed (run by CAPTURE_LAYER)")

    cmd_CLP_SET_help = ("clp: turn layer inspection on or off from the next"
                        " layer (CLP_SET ENABLE=1|0; CLP_ENABLE / CLP_DISABLE)")

    def cmd_CLP_SET(self, gcmd):
        self.enabled = bool(gcmd.get_int('ENABLE', minval=0, maxval=1))

    def cmd_CLP_HOLD(self, gcmd):
        layer = gcmd.get_int('LAYER', minval=1)
        z = gcmd.get_float('Z', minval=0.)
        enabled = self.enabled
        bbox = [gcmd.get_float(k, None) for k in ('XMIN', 'YMIN', 'XMAX',
                                                    'YMAX')]
        if self.current is not None:
            raise gcmd.error("clp: CLP_HOLD inside a hold")
        if self.v_sd is None or not self.v_sd.is_active():
            self._say("layer %d not inspected: CAPTURE_LAYER holds only a"
                      " print from the virtual SD card (it is written into"
                      " the G-code by clp prepare)" % (layer,))
            return
        file_path = self.v_sd.file_path() or ""
        self._note_print(file_path, layer)
        self.holds += 1
        token = os.urandom(16).hex() if hasattr(bytes, 'hex') else \
            os.urandom(16).encode('hex')
        h = Hold(self.reactor, self.holds, token, layer, z, file_path)
        params = {'hold': h.id, 'token': token, 'layer': layer, 'z': z,
                  'bbox': bbox if None not in bbox else None,
                  'file': file_path, 'skip': '' if enabled else 'disabled'}
        pr = self.pause_resume
        if enabled and pr is not None and (pr.pause_command_sent
                                           or pr.is_paused):
            params['skip'] = 'a pause is pending'
        webhooks = self.printer.lookup_object('webhooks')
        try:
            if not self.controller:
                raise self.printer.command_error("the controller said goodbye")
            webhooks.call_remote_method(REMOTE_METHOD, **params)
        except self.printer.command_error:
            self.counts['no_controller'] += 1
            self._remember(h, 'no controller', "")
            if enabled:
                self._say_once('controller', "no clp controller is connected"
                               " (the [clp_klipper] Moonraker component or"
                               " clp agent): layers are printed without"
                               " inspection", error=True)
            return
        if params['skip']:
            # The controller records the layer as not inspected; no hold.
            self.counts['skipped'] += 1
            self._remember(h, 'skipped', params['skip'])
            return
        self.current = h
        try:
            self._hold(h)
        finally:
            self.current = None

    def _hold(self, h):
        # 2. wait for the controller to take the hold up; nothing has moved.
        deadline = h.started + self.start_timeout
        while h.accepted is None and h.end is None:
            now = self.reactor.monotonic()
            if now >= deadline or self.printer.is_shutdown():
                break
            h.wait(min(deadline, now + IDLE_WAKE))
        if not h.accepted:
            if h.accepted is None and h.end is None:
                self.counts['no_controller'] += 1
                self._remember(h, 'no answer', "")
                self._say("layer %d not inspected: the controller did not"
                          " answer within %.1f s" % (h.layer,
                                                      self.start_timeout),
                          error=True)
            else:
                self.counts['declined'] += 1
                self._remember(h, 'declined', h.decline_reason)
            self._drop_blocks(h, "the hold was not taken up")
            h.taken.complete(False)
            return
        # 3. the head is ours: retract, lift, then run what the controller
        #    sends until the hold ends.
        try:
            resume = self._take(h)
        except self.printer.command_error as e:
            h.taken.complete(False)
            # e.g. a retraction refused with a cold extruder: never end the print for it
            h.end = ('refused', "")
            self._drop_blocks(h, "hold %d ended: refused" % (h.id,))
            self._remember(h, 'refused', str(e))
            self._say("layer %d not inspected: the hold's own moves were refused"
                      " (%s)" % (h.layer, e), error=True)
            self._restore_only()
            return
        self.counts['held'] += 1
        e0 = self._e()
        h.active = True
        h.taken.complete(True)
        outcome, message = self._serve(h)
        h.active = False
        # What the controller's blocks extruded (ironing), as Klipper's toolhead counts it.
        self.extruded = (self.extruded + [[h.layer, round(self._e() - e0, 5)]])[-200:]
        self._drop_blocks(h, "hold %d ended: %s" % (h.id, outcome))
        if self.printer.is_shutdown():
            self._remember(h, outcome, message)
            return
        # 4. back to the layer end, in the file's modes; or, captured over
        #    the wipe's start (the file's WIPE_Z comes next), stay there.
        pr = self.pause_resume
        stay = (h.stay and outcome == 'released' and not h.pause_after
                and not (pr is not None and pr.pause_command_sent))
        self._give_back(resume, stay)
        self._remember(h, outcome, message)
        if message:
            self._say(message, error=outcome in QUIET_FAILURES)
        if h.pause_after:
            self.counts['handed'] += 1
            self.gcode.run_script_from_command("PAUSE")

    def _serve(self, h):
        while True:
            now = self.reactor.monotonic()
            why = self._must_end(h, now)
            if why is not None:
                return why
            if h.blocks:
                script, done = h.blocks.pop(0)
                err = self._run_block(h, script)
                # where the block left the head: the controller's next state, no query needed
                done.complete((err, self._gcode_position()))
                h.last_word = self.reactor.monotonic()
                continue
            h.wait(now + IDLE_WAKE)

    def _must_end(self, h, now):
        if self.printer.is_shutdown():
            return 'shutdown', ""
        if h.end is not None and not h.blocks or \
                h.end is not None and h.end[0] != 'released':
            return h.end
        pr = self.pause_resume
        if pr is not None and pr.pause_command_sent:
            self.counts['ended_early'] += 1
            return 'paused', ("layer %d: a pause was requested during the"
                              " inspection (filament runout?): inspection"
                              " ended, the pause follows" % (h.layer,))
        if h.conn is not None and h.conn.is_closed():
            return 'controller gone', ("layer %d: the controller's"
                                       " connection closed: the print goes"
                                       " on" % (h.layer,))
        if now - h.last_word > self.watchdog_timeout:
            self.counts['watchdog'] += 1
            return 'watchdog', ("layer %d: no word from the controller for"
                                " %.0f s: the print goes on without the"
                                " inspection" % (h.layer,
                                                 self.watchdog_timeout))
        if now - h.started > self.max_hold:
            self.counts['cap'] += 1
            return 'cap', ("layer %d: the hold reached max_hold (%.0f s):"
                           " the print goes on" % (h.layer, self.max_hold))
        return None

    def _run_block(self, h, script):
        if self.v_sd is None or not self.v_sd.is_active() or \
                (self.v_sd.file_path() or "") != h.file_path:
            return "the print of %s is no longer running" % (h.file_path,)
        try:
            self.gcode.run_script_from_command(script)
        except self.printer.command_error as e:
            return str(e) or "error"
        return None

    def _drop_blocks(self, h, why):
        blocks, h.blocks = h.blocks, []
        for script, done in blocks:
            done.complete((why, None))

    def _remember(self, h, outcome, message):
        logging.info("clp_hold: hold %d layer %d %s after %.4f s", h.id,
                     h.layer, outcome, self.reactor.monotonic() - h.started)
        self.last = {'hold': h.id, 'layer': h.layer, 'outcome': outcome,
                     'message': message,
                     'duration': round(self.reactor.monotonic() - h.started,
                                       3)}

    # ---- the head: take it, give it back ---------------------------------
    def _gcode_position(self):
        gm = self.printer.lookup_object('gcode_move')
        pos = gm.get_status(self.reactor.monotonic())['gcode_position']
        return [pos[0], pos[1], pos[2]]

    def _e(self):
        return self.toolhead.get_position()[3]

    def _take(self, h):
        pos = self._gcode_position()
        lines = ["SAVE_GCODE_STATE NAME=%s" % (SAVED_STATE,), "G90", "M83"]
        if self.retract > 0.:
            lines.append("G1 E-%.5f F%.1f" % (self.retract,
                                               self.retract_speed * 60.))
        zmax = self.toolhead.get_status(
            self.reactor.monotonic())['axis_maximum'][2]
        lift_z = min(max(pos[2], h.z) + self.lift, zmax)
        if lift_z > pos[2]:
            lines.append("G1 Z%.4f F%.1f" % (lift_z, self.z_speed * 60.))
        lines.append("M400")
        self.gcode.run_script_from_command("\n".join(lines))
        return pos

    def _restore_only(self):
        try:
            self.gcode.run_script_from_command(
                "RESTORE_GCODE_STATE NAME=%s" % (SAVED_STATE,))
        except self.printer.command_error:
            pass

    def _give_back(self, resume, stay=False):
        here = self._gcode_position()
        lift_z = max(here[2], resume[2] + self.lift)
        lines = ["G90", "M83"]
        if stay and here[2] >= resume[2] - 1e-6:
            # Over the wipe's start, above the layer: WIPE_Z travels on from
            # here (no way back over the part); the ooze meanwhile is wiped.
            self.counts['stayed'] += 1
        else:
            if lift_z > here[2] + 1e-6:
                lines.append("G1 Z%.4f F%.1f" % (lift_z, self.z_speed * 60.))
            lines.append("G1 X%.4f Y%.4f F%.1f" % (resume[0], resume[1],
                                                     self.travel_speed * 60.))
            lines.append("G1 Z%.4f F%.1f" % (resume[2], self.z_speed * 60.))
        if self.retract > 0.:
            lines.append("G1 E%.5f F%.1f" % (self.retract,
                                              self.retract_speed * 60.))
        # Modes, feedrate, factors and the file's E coordinate as the
        # layer ended (whatever the controller extruded in between).
        lines.append("RESTORE_GCODE_STATE NAME=%s" % (SAVED_STATE,))
        try:
            self.gcode.run_script_from_command("\n".join(lines))
        except self.printer.command_error as e:
            # Never let the hold's own return end the print.
            self._say("returning to the layer end failed: %s" % (e,),
                      error=True)

    # ---- webhooks -------------------------------------------------------
    def _owned(self, web_request):
        h = self.current
        hold = web_request.get_int('hold')
        token = web_request.get_str('token')
        if h is None or h.id != hold:
            raise web_request.error("clp_hold: hold %d is not active%s" % (
                hold, "" if h is None else " (active: %d)" % (h.id,)))
        if token != h.token:
            raise web_request.error("clp_hold: wrong token for hold %d"
                                    % (hold,))
        h.last_word = self.reactor.monotonic()
        return h

    def _handle_accept(self, web_request):
        h = self._owned(web_request)
        if h.accepted is not None:
            raise web_request.error("clp_hold: hold %d already answered"
                                    % (h.id,))
        h.accepted = bool(web_request.get('inspect', True))
        h.decline_reason = web_request.get_str('reason', "")
        h.conn = web_request.get_client_connection()
        h.wake()
        web_request.send({'hold': h.id, 'accepted': h.accepted})

    def _handle_run(self, web_request):
        h = self._owned(web_request)
        script = web_request.get_str('script')
        if not h.accepted or h.end is not None:
            raise web_request.error("clp_hold: hold %d is ending" % (h.id,))
        done = self.reactor.completion()
        h.blocks.append((script, done))
        h.wake()
        err, pos = done.wait()
        if err:
            raise web_request.error(err)
        web_request.send({'hold': h.id, 'ok': True, 'position': pos})

    def _handle_keepalive(self, web_request):
        h = self._owned(web_request)
        web_request.send({'hold': h.id,
                          'left': round(self.watchdog_timeout, 3)})

    def _handle_state(self, web_request):
        # At once (objects/query waits for the next status tick, up to 0.25 s): where
        # the head is once the hold took it (retracted, lifted), and what is excluded.
        h = self._owned(web_request)
        taken = h.taken.wait(self.reactor.monotonic() + self.start_timeout)
        eo = self.printer.lookup_object('exclude_object', None)
        excluded = []
        if eo is not None:
            excluded = list(eo.get_status(self.reactor.monotonic())
                            .get('excluded_objects') or [])
        web_request.send({'hold': h.id, 'active': bool(taken and h.active),
                          'position': self._gcode_position(),
                          'excluded_objects': excluded})

    def _handle_respond(self, web_request):
        self._owned(web_request)
        self._say(web_request.get_str('message'),
                  error=bool(web_request.get('error', False)))
        web_request.send({'ok': True})

    def _handle_say(self, web_request):
        self._say(web_request.get_str('message'),
                  error=bool(web_request.get('error', False)))
        web_request.send({'ok': True})

    def _handle_set(self, web_request):
        self.enabled = bool(web_request.get('enabled', self.enabled))
        self.controller = bool(web_request.get('controller', self.controller))
        web_request.send({'enabled': self.enabled, 'controller': self.controller})

    def _handle_release(self, web_request):
        h = self._owned(web_request)
        outcome = web_request.get_str('outcome', 'released')
        if outcome not in ('released', 'handed', 'ended'):
            raise web_request.error("clp_hold: outcome must be released,"
                                    " handed or ended")
        message = web_request.get_str('message', "")
        if h.accepted is None:
            h.accepted = False
            h.decline_reason = message
        h.pause_after = outcome == 'handed'
        h.stay = outcome == 'released' and bool(web_request.get_int('stay', 0))
        if outcome == 'ended':
            self.counts['ended_early'] += 1
        h.end = (outcome, message)
        if outcome != 'released':
            # a pause or cancel is waiting: queued blocks are dropped now
            self._drop_blocks(h, "hold %d ended: %s" % (h.id, outcome))
        h.wake()
        web_request.send({'hold': h.id, 'outcome': outcome})

    def _end(self, h, outcome, message):
        h.end = (outcome, message)
        self._drop_blocks(h, "hold %d ended: %s" % (h.id, outcome))
        h.wake()


def load_config(config):
    return ClpHold(config)
