// force_daq.ino - reference firmware for the hapbridge serial force DAQ.
//
// Board: Teensy 4.x (or an STM32 with the Arduino core); ADC: TI ADS1256
// (24-bit delta-sigma, PGA 1..64) on SPI, reading FUTEK LLB-130 bridges
// (differential inputs AIN0-AIN1, AIN2-AIN3, AIN4-AIN5). Streams the frames of
// docs/force_daq.md over USB CDC:
//
//   A5 5A | n_channels u8 | status u8 | seq u16 | timestamp_us u32 | n x int32 counts | CRC-16/CCITT-FALSE u16
//   (little-endian; CRC over everything after the sync bytes)
//
// Not compiled in CI. Register values follow the ADS1256 datasheet (SBAS288);
// check them against your revision, and the wiring pins below against your board.

#include <Arduino.h>
#include <SPI.h>

// ---- configuration --------------------------------------------------------
static const uint8_t N_CHANNELS = 1;        // 1..3 bridges
static const uint8_t PIN_CS = 10;
static const uint8_t PIN_DRDY = 9;
static const uint8_t PIN_RESET = 8;
static const uint8_t PGA_CODE = 6;          // ADCON bits 2:0: 6 -> gain 64
static const uint8_t DRATE_CODE = 0xB0;     // 2000 SPS (0xA1 = 1000 SPS, 0xC0 = 3750 SPS)
static const uint8_t MUX[3] = {0x01, 0x23, 0x45};  // AINP << 4 | AINN per channel
static const int32_t FULL_SCALE = 0x7FFFFF;

// ---- ADS1256 commands and registers ----------------------------------------
static const uint8_t CMD_WAKEUP = 0x00, CMD_RDATA = 0x01, CMD_RDATAC = 0x03, CMD_SDATAC = 0x0F;
static const uint8_t CMD_WREG = 0x50, CMD_SELFCAL = 0xF0, CMD_SYNC = 0xFC, CMD_RESET = 0xFE;
static const uint8_t REG_STATUS = 0x00, REG_MUX = 0x01, REG_ADCON = 0x02, REG_DRATE = 0x03;

static const uint8_t STATUS_SATURATED = 0x01, STATUS_ADC_FAULT = 0x02, STATUS_RESET = 0x04;

static SPISettings spi(1900000, MSBFIRST, SPI_MODE1);  // SCLK <= fCLKIN / 4 (7.68 MHz crystal)
static uint16_t seq = 0;
static uint8_t reset_flag = STATUS_RESET;     // set in the frames until the host has seen some

// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor (check 0x29B1).
static uint16_t crc16_ccitt(const uint8_t *p, size_t n) {
  uint16_t crc = 0xFFFF;
  while (n--) {
    crc ^= (uint16_t)(*p++) << 8;
    for (uint8_t b = 0; b < 8; ++b) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
  }
  return crc;
}

static bool wait_drdy(uint32_t timeout_us) {
  uint32_t t0 = micros();
  while (digitalRead(PIN_DRDY) == HIGH) {
    if (micros() - t0 > timeout_us) return false;
  }
  return true;
}

static void ads_cmd(uint8_t c) {
  SPI.beginTransaction(spi);
  digitalWrite(PIN_CS, LOW);
  SPI.transfer(c);
  digitalWrite(PIN_CS, HIGH);
  SPI.endTransaction();
}

static void ads_wreg(uint8_t reg, uint8_t value) {
  SPI.beginTransaction(spi);
  digitalWrite(PIN_CS, LOW);
  SPI.transfer(CMD_WREG | reg);
  SPI.transfer(0x00);  // one register
  SPI.transfer(value);
  digitalWrite(PIN_CS, HIGH);
  SPI.endTransaction();
}

static int32_t ads_read_data() {
  SPI.beginTransaction(spi);
  digitalWrite(PIN_CS, LOW);
  SPI.transfer(CMD_RDATA);
  delayMicroseconds(7);  // t6 = 50 tCLKIN
  uint32_t v = ((uint32_t)SPI.transfer(0) << 16) | ((uint32_t)SPI.transfer(0) << 8) | SPI.transfer(0);
  digitalWrite(PIN_CS, HIGH);
  SPI.endTransaction();
  if (v & 0x800000) v |= 0xFF000000;  // sign-extend 24 -> 32 bits
  return (int32_t)v;
}

void setup() {
  Serial.begin(115200);  // USB CDC: the rate is ignored
  pinMode(PIN_CS, OUTPUT);
  digitalWrite(PIN_CS, HIGH);
  pinMode(PIN_DRDY, INPUT);
  pinMode(PIN_RESET, OUTPUT);
  digitalWrite(PIN_RESET, LOW);
  delay(1);
  digitalWrite(PIN_RESET, HIGH);
  delay(5);
  SPI.begin();
  wait_drdy(100000);
  ads_cmd(CMD_SDATAC);
  ads_wreg(REG_STATUS, 0x06);          // MSB first, auto-calibration on, input buffer on
  ads_wreg(REG_MUX, MUX[0]);
  ads_wreg(REG_ADCON, PGA_CODE);       // clock out off, sensor detect off, PGA
  ads_wreg(REG_DRATE, DRATE_CODE);
  ads_cmd(CMD_SELFCAL);
  wait_drdy(500000);
}

void loop() {
  int32_t counts[3] = {0, 0, 0};
  uint8_t status = reset_flag;
  uint32_t t_us = 0;
  for (uint8_t c = 0; c < N_CHANNELS; ++c) {
    if (N_CHANNELS > 1) {
      // switch the multiplexer, restart the conversion, wait for the settled result
      ads_wreg(REG_MUX, MUX[c]);
      ads_cmd(CMD_SYNC);
      delayMicroseconds(4);
      ads_cmd(CMD_WAKEUP);
    }
    if (!wait_drdy(20000)) {
      status |= STATUS_ADC_FAULT;  // no conversion: report it rather than send a stale value
      continue;
    }
    if (c == 0) t_us = micros();
    counts[c] = ads_read_data();
    if (counts[c] >= FULL_SCALE || counts[c] <= -FULL_SCALE - 1) status |= STATUS_SATURATED;
  }

  uint8_t frame[10 + 4 * 3 + 2];
  size_t n = 0;
  frame[n++] = 0xA5;
  frame[n++] = 0x5A;
  frame[n++] = N_CHANNELS;
  frame[n++] = status;
  frame[n++] = (uint8_t)(seq & 0xFF);
  frame[n++] = (uint8_t)(seq >> 8);
  for (uint8_t b = 0; b < 4; ++b) frame[n++] = (uint8_t)(t_us >> (8 * b));
  for (uint8_t c = 0; c < N_CHANNELS; ++c)
    for (uint8_t b = 0; b < 4; ++b) frame[n++] = (uint8_t)((uint32_t)counts[c] >> (8 * b));
  uint16_t crc = crc16_ccitt(frame + 2, n - 2);
  frame[n++] = (uint8_t)(crc & 0xFF);
  frame[n++] = (uint8_t)(crc >> 8);
  if (Serial.availableForWrite() >= (int)n) {  // never block the conversion loop: drop instead
    Serial.write(frame, n);
    if (seq > 1000) reset_flag = 0;
  }
  ++seq;  // a dropped frame still advances seq, so the host counts the gap
}
