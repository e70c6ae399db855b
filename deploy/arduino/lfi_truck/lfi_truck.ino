// lfi_truck: the board side of lfi's Arduino servo protocol (services/actor/truck_io.py).
//
// The host writes one ASCII line per control step and on every brake:
//
//     S<steer_us> T<throttle_us>\n        e.g. "S1500 T1500\n"
//
// two pulse widths in whole microseconds, 500..2500, decimal without sign or leading
// zeros, one space between them, ending in a single '\n' (no '\r'). This sketch writes a
// valid line's pulses to the steering servo and the ESC, drops any line that does not
// match exactly (or runs past 16 bytes), and, as its own last line of defence, returns
// both outputs to centre/neutral when no valid line has arrived for 0.5 s: a dead host,
// a pulled cable or a wedged USB link stops the truck without the host's help.
//
// Set CENTRE_US and NEUTRAL_US to the truck settings' steering.centre_us and
// throttle.neutral_us, and the pins to your wiring. Use serial.settle_s = 2 in the
// truck settings: most boards reset when the port opens (see
// docs/troubleshooting.md). Build: arduino-cli compile --fqbn arduino:avr:uno deploy/arduino/lfi_truck
// (or the Arduino IDE, or Debian's arduino-mk).

#include <Servo.h>

const uint8_t STEER_PIN = 9;
const uint8_t THROTTLE_PIN = 10;
const unsigned long BAUD = 115200;
const int CENTRE_US = 1500;   // steering straight ahead
const int NEUTRAL_US = 1500;  // the ESC idles (and arms) at this
const int MIN_US = 500;       // the protocol's range: anything outside is a malformed line
const int MAX_US = 2500;
const unsigned long TIMEOUT_MS = 500;  // no valid line for this long: centre and neutral
const uint8_t MAX_LINE = 16;  // longer lines are dropped whole (a valid one is at most 12)

Servo steer;
Servo throttle;
char line[MAX_LINE + 1];
uint8_t length = 0;
bool overflow = false;  // the current line ran past MAX_LINE: drop it at its '\n'
unsigned long lastValidMs = 0;
bool timedOut = true;   // outputs at centre/neutral until the first valid line

// Reads an integer 500..2500 written without sign or leading zeros at *p, advancing p.
// Returns -1 if the text there is not one.
int readPulse(const char *&p) {
  if (*p < '1' || *p > '9') return -1;  // a digit, and not a leading zero
  long value = 0;
  uint8_t digits = 0;
  while (*p >= '0' && *p <= '9') {
    if (++digits > 4) return -1;
    value = value * 10 + (*p - '0');
    p++;
  }
  return (value >= MIN_US && value <= MAX_US) ? (int)value : -1;
}

// Parses "S<steer> T<throttle>" (the line without its '\n'); false if it does not match exactly.
bool parseLine(const char *text, int &steerUs, int &throttleUs) {
  const char *p = text;
  if (*p++ != 'S') return false;
  steerUs = readPulse(p);
  if (steerUs < 0 || *p++ != ' ' || *p++ != 'T') return false;
  throttleUs = readPulse(p);
  return throttleUs >= 0 && *p == '\0';
}

void applyNeutral() {
  steer.writeMicroseconds(CENTRE_US);
  throttle.writeMicroseconds(NEUTRAL_US);
}

void endOfLine() {
  int steerUs, throttleUs;
  line[length] = '\0';
  if (!overflow && parseLine(line, steerUs, throttleUs)) {
    steer.writeMicroseconds(steerUs);
    throttle.writeMicroseconds(throttleUs);
    lastValidMs = millis();
    timedOut = false;
  }
  length = 0;
  overflow = false;
}

void setup() {
  // Attach with the protocol's range: Servo's default (544..2400 us) would clip valid pulses.
  steer.attach(STEER_PIN, MIN_US, MAX_US);
  throttle.attach(THROTTLE_PIN, MIN_US, MAX_US);
  applyNeutral();  // an ESC arms only on a neutral pulse
  Serial.begin(BAUD);
}

void loop() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\n') {
      endOfLine();
    } else if (length < MAX_LINE) {
      line[length++] = c;  // a '\r' or any other stray byte makes the line fail to parse
    } else {
      overflow = true;
    }
  }
  // Unsigned subtraction: correct across millis() wrapping after ~49 days.
  if (!timedOut && millis() - lastValidMs >= TIMEOUT_MS) {
    applyNeutral();
    timedOut = true;
  }
}
