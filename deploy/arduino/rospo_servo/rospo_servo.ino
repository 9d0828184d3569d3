// rospo_servo: the four turret servos of the ROSPO platform, driven over USB serial.
//
// Protocol: see hardware/rospo/servo_protocol.py (module docstring, the reference). In short,
// tk3 framing '^' payload '$' with ^ $ \ ! escaped as '\' + complement, big-endian integers,
// angles in int16 centi-degrees from neutral (0 = 1500 us pulse).
//   host -> board: '?' identify, 'a' seq + 4 angles, 'l' 4 x (min, max), 'f' feedback period ms,
//                  't' failsafe timeout ms + mode (0 hold, 1 neutral)
//   board -> host: '?' id text, 'F' feedback (20 bytes), 'K' type + result, 'N'/'E' text
// The Python model hardware/rospo/emulated_devices.py:ServoBoardModel mirrors this file: change
// both together.
//
// Safety on the board: targets are clamped to the soft limits, which are always inside the
// compiled hard limits; motion is rate limited; with no 'a' for the failsafe timeout the servos
// hold where they are (or go to neutral, mode 1). At reset the servos go to neutral.
//
// Build: Arduino Uno/Nano (ATmega328P), Servo library; 115200 baud, 8N1.

#include <Servo.h>

// ---- compiled constants (ServoBoardModelConfig has the same values)
static const char ID_TEXT[] = "rospo-servo1.0";
static const uint8_t SERVOS = 4;
static const uint8_t SERVO_PINS[SERVOS] = {3, 5, 6, 9};
static const int16_t HARD_MIN_CDEG = -9000;
static const int16_t HARD_MAX_CDEG = 9000;
static const int16_t NEUTRAL_US = 1500;
static const int16_t US_PER_9000_CDEG = 500;  // pulse change for 90 degrees
static const float SLEW_CDEG_PER_S = 36000.0;  // 360 degrees per second
static const uint16_t DEFAULT_FEEDBACK_MS = 20;
static const uint16_t DEFAULT_TIMEOUT_MS = 500;
static const uint8_t MAX_PAYLOAD = 64;

static const uint8_t FRAME_START = '^';
static const uint8_t FRAME_END = '$';
static const uint8_t ESCAPE = '\\';
static const uint8_t ABORT = '!';

static const uint8_t STATUS_FAILSAFE = 0x01;
static const uint8_t STATUS_CLAMPED = 0x02;
static const uint8_t STATUS_MOVING = 0x04;
static const uint8_t STATUS_NEVER_COMMANDED = 0x08;
static const uint8_t STATUS_RX_ERROR = 0x10;

static const uint8_t ACK_OK = 0;
static const uint8_t ACK_BAD_LENGTH = 1;
static const uint8_t ACK_BAD_VALUE = 2;

struct Channel {
  int16_t min_cdeg;
  int16_t max_cdeg;
  int16_t target_cdeg;
  float position_cdeg;
};

static Servo servos[SERVOS];
static Channel channels[SERVOS];

static uint16_t feedback_ms = DEFAULT_FEEDBACK_MS;
static uint16_t timeout_ms = DEFAULT_TIMEOUT_MS;
static uint8_t failsafe_mode = 0;  // 0 hold, 1 neutral
static bool failsafe = false;
static bool clamped = false;
static bool commanded = false;
static bool rx_error = false;
static uint8_t last_seq = 0;
static uint8_t feedback_seq = 0;
static unsigned long last_command_ms = 0;
static unsigned long next_feedback_ms = 0;
static unsigned long last_step_us = 0;

// ---- receiver state (same rules as hardware/rospo/tk3.py FrameDecoder)
static uint8_t rx_buf[MAX_PAYLOAD];
static uint8_t rx_len = 0;
static bool rx_in_frame = false;
static bool rx_escape = false;
static bool rx_dropping = false;

// ---- sending

static void send_byte(uint8_t b) {
  if (b == FRAME_START || b == FRAME_END || b == ESCAPE || b == ABORT) {
    Serial.write(ESCAPE);
    b = ~b;
  }
  Serial.write(b);
}

static void send_frame(const uint8_t *payload, uint8_t len) {
  Serial.write(FRAME_START);
  for (uint8_t i = 0; i < len; i++) send_byte(payload[i]);
  Serial.write(FRAME_END);
}

static void put16(uint8_t *p, int16_t v) {
  p[0] = (uint16_t)v >> 8;
  p[1] = (uint16_t)v & 0xff;
}

static int16_t get16(const uint8_t *p) {
  return (int16_t)(((uint16_t)p[0] << 8) | p[1]);
}

static void send_ack(uint8_t type, uint8_t result) {
  uint8_t p[3] = {'K', type, result};
  send_frame(p, sizeof p);
}

static void send_text(char level, const char *text) {
  uint8_t p[MAX_PAYLOAD];
  uint8_t n = 0;
  p[n++] = level;
  while (*text && n < MAX_PAYLOAD) p[n++] = *text++;
  send_frame(p, n);
}

static int16_t clamp16(int16_t v, int16_t lo, int16_t hi) {
  return v < lo ? lo : (v > hi ? hi : v);
}

static void send_feedback() {
  uint8_t p[20];
  uint8_t status = 0;
  if (failsafe) status |= STATUS_FAILSAFE;
  if (clamped) status |= STATUS_CLAMPED;
  if (!commanded) status |= STATUS_NEVER_COMMANDED;
  if (rx_error) status |= STATUS_RX_ERROR;
  rx_error = false;
  for (uint8_t i = 0; i < SERVOS; i++)
    if ((int16_t)lround(channels[i].position_cdeg) != channels[i].target_cdeg)
      status |= STATUS_MOVING;
  feedback_seq++;
  p[0] = 'F';
  p[1] = feedback_seq;
  p[2] = status;
  p[3] = last_seq;
  for (uint8_t i = 0; i < SERVOS; i++) {
    put16(p + 4 + 2 * i, channels[i].target_cdeg);
    put16(p + 12 + 2 * i, (int16_t)lround(channels[i].position_cdeg));
  }
  send_frame(p, sizeof p);
}

// ---- commands (decode_host_command in servo_protocol.py)

static void handle_frame(const uint8_t *p, uint8_t n) {
  switch (p[0]) {
    case '?':
      if (n != 1) { rx_error = true; return; }
      {
        uint8_t reply[MAX_PAYLOAD];
        uint8_t len = 0;
        reply[len++] = '?';
        for (const char *c = ID_TEXT; *c && len < MAX_PAYLOAD; c++) reply[len++] = *c;
        send_frame(reply, len);
      }
      return;

    case 'a':
      if (n != 10) { rx_error = true; return; }
      last_seq = p[1];
      commanded = true;
      failsafe = false;
      last_command_ms = millis();
      clamped = false;
      for (uint8_t i = 0; i < SERVOS; i++) {
        int16_t want = get16(p + 2 + 2 * i);
        channels[i].target_cdeg = clamp16(want, channels[i].min_cdeg, channels[i].max_cdeg);
        if (channels[i].target_cdeg != want) clamped = true;
      }
      return;

    case 'l': {
      if (n != 17) { rx_error = true; send_ack('l', ACK_BAD_LENGTH); return; }
      int16_t lo[SERVOS], hi[SERVOS];
      for (uint8_t i = 0; i < SERVOS; i++) {
        lo[i] = get16(p + 1 + 4 * i);
        hi[i] = get16(p + 3 + 4 * i);
        if (lo[i] < HARD_MIN_CDEG) lo[i] = HARD_MIN_CDEG;
        if (hi[i] > HARD_MAX_CDEG) hi[i] = HARD_MAX_CDEG;
        if (lo[i] > hi[i]) { send_ack('l', ACK_BAD_VALUE); return; }
      }
      for (uint8_t i = 0; i < SERVOS; i++) {
        channels[i].min_cdeg = lo[i];
        channels[i].max_cdeg = hi[i];
        channels[i].target_cdeg = clamp16(channels[i].target_cdeg, lo[i], hi[i]);
      }
      send_ack('l', ACK_OK);
      return;
    }

    case 'f':
      if (n != 3) { rx_error = true; send_ack('f', ACK_BAD_LENGTH); return; }
      feedback_ms = ((uint16_t)p[1] << 8) | p[2];
      next_feedback_ms = millis();
      send_ack('f', ACK_OK);
      return;

    case 't':
      if (n != 4) { rx_error = true; send_ack('t', ACK_BAD_LENGTH); return; }
      if (p[3] > 1) { rx_error = true; send_ack('t', ACK_BAD_VALUE); return; }
      timeout_ms = ((uint16_t)p[1] << 8) | p[2];
      failsafe_mode = p[3];
      send_ack('t', ACK_OK);
      return;

    default:
      rx_error = true;
      return;
  }
}

// ---- framing receiver

static void rx_byte(uint8_t c) {
  if (!rx_in_frame) {
    if (c == FRAME_START) {
      rx_in_frame = true;
      rx_escape = rx_dropping = false;
      rx_len = 0;
    }
    return;  // bytes outside frames are ignored
  }
  switch (c) {
    case FRAME_START:  // restart
      if (!rx_dropping && (rx_len || rx_escape)) rx_error = true;
      rx_escape = rx_dropping = false;
      rx_len = 0;
      return;
    case ABORT:
      if (!rx_dropping) rx_error = true;
      rx_in_frame = false;
      return;
    case FRAME_END:
      rx_in_frame = false;
      if (rx_dropping) return;
      if (rx_escape || rx_len == 0) { rx_error = true; return; }
      handle_frame(rx_buf, rx_len);
      return;
    case ESCAPE:
      if (rx_dropping) return;
      if (rx_escape) { rx_error = true; rx_dropping = true; return; }
      rx_escape = true;
      return;
    default:
      if (rx_dropping) return;
      if (rx_len >= MAX_PAYLOAD) { rx_error = true; rx_dropping = true; return; }
      if (rx_escape) { c = ~c; rx_escape = false; }
      rx_buf[rx_len++] = c;
  }
}

// ---- servos

static void write_servo(uint8_t i) {
  long us = NEUTRAL_US + lround(channels[i].position_cdeg * US_PER_9000_CDEG / 9000.0);
  servos[i].writeMicroseconds((int)us);
}

static void step_servos() {
  unsigned long now_us = micros();
  float step = SLEW_CDEG_PER_S * (float)(now_us - last_step_us) * 1e-6;
  last_step_us = now_us;

  if (commanded && !failsafe && timeout_ms > 0 &&
      (unsigned long)(millis() - last_command_ms) > timeout_ms) {
    failsafe = true;
    for (uint8_t i = 0; i < SERVOS; i++) {
      if (failsafe_mode == 1)
        channels[i].target_cdeg = clamp16(0, channels[i].min_cdeg, channels[i].max_cdeg);
      else
        channels[i].target_cdeg = (int16_t)lround(channels[i].position_cdeg);
    }
  }

  for (uint8_t i = 0; i < SERVOS; i++) {
    float error = channels[i].target_cdeg - channels[i].position_cdeg;
    if (error > step) error = step;
    if (error < -step) error = -step;
    channels[i].position_cdeg += error;
    write_servo(i);
  }
}

void setup() {
  for (uint8_t i = 0; i < SERVOS; i++) {
    channels[i].min_cdeg = HARD_MIN_CDEG;
    channels[i].max_cdeg = HARD_MAX_CDEG;
    channels[i].target_cdeg = 0;
    channels[i].position_cdeg = 0.0;
    servos[i].attach(SERVO_PINS[i]);
    write_servo(i);
  }
  Serial.begin(115200);
  last_step_us = micros();
  next_feedback_ms = millis();
  send_text('N', "rospo-servo ready");
}

void loop() {
  while (Serial.available() > 0) rx_byte((uint8_t)Serial.read());

  step_servos();

  unsigned long now_ms = millis();
  if (feedback_ms > 0 && (long)(now_ms - next_feedback_ms) >= 0) {
    next_feedback_ms += feedback_ms;
    if ((long)(now_ms - next_feedback_ms) > 0) next_feedback_ms = now_ms;  // no catch-up burst
    send_feedback();
  }
}
