//! A kinematic plant for tests and benchmarks of the controller: no physics
//! (that is quad-sim's), just servos that reach their commands, so that every
//! state, guard and fault rule can be driven deterministically and fast.

use quad_can::{HomeState, Mode, ServoCommand, ServoState};
use quad_config::{SERVOS, ServoId};

use crate::*;

/// The controller of the shipped configuration (`config/quad_v2.toml` and its URDF).
pub fn shipped_controller() -> Controller {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.toml");
    let cfg = quad_config::RobotConfig::load(&path).expect("the shipped configuration loads");
    let urdf = cfg.read_urdf().expect("the shipped URDF loads");
    let (p, m) = ControlParams::new(&cfg, &urdf).expect("the shipped configuration is consistent");
    Controller::new(p, m)
}

/// The plant's cycle, ns (400 Hz).
pub const PERIOD_NS: u64 = 2_500_000;

/// Servos that do what they are told at once; knees stop at their hard stop
/// with moteus' limit code 102; an IMU that reads level; diagnostic requests
/// acknowledged the next cycle. Its fields are the faults to inject.
#[derive(Debug, Clone)]
pub struct KinematicPlant {
    pub q: [f64; SERVOS],
    pub mode: [Mode; SERVOS],
    pub fault: [i8; SERVOS],
    pub torque: [f64; SERVOS],
    pub voltage: f64,
    /// Each servo's board temperature, °C.
    pub temperature_c: [f64; SERVOS],
    pub silent: [bool; SERVOS],
    /// Jammed: the joint does not move, whatever the servo is told.
    pub stuck: [bool; SERVOS],
    pub knee_stop: [f64; 4],
    /// Joint angle the servo reports = q + offset (re-zeroing moves it).
    pub offset: [f64; SERVOS],
    /// Register 0x00c: latched from the rotor at power-up, output once re-zeroed.
    pub home_state: [HomeState; SERVOS],
    pub t: u64,
    pub seq: u32,
    pub request: Request,
    pub ack: Option<DiagAck>,
    pub refuse_diag: bool,
    pub imu: ImuInput,
    pub diag_log: Vec<DiagRequest>,
}

impl KinematicPlant {
    pub fn new(c: &Controller) -> Self {
        let p = c.params();
        let mut q = [0.0; SERVOS];
        for id in ServoId::all() {
            q[id.index()] = p.home[id.leg().index()][id.joint().index()];
        }
        // a power-up reading off by a little: homing must make it right
        let offset = std::array::from_fn(|i| 0.01 * ((i % 3) as f64 - 1.0));
        KinematicPlant {
            q,
            mode: [Mode::Stopped; SERVOS],
            fault: [0; SERVOS],
            torque: [0.0; SERVOS],
            voltage: 22.2,
            temperature_c: [30.0; SERVOS],
            silent: [false; SERVOS],
            stuck: [false; SERVOS],
            knee_stop: p.homing.knee_stop_rad,
            offset,
            home_state: [HomeState::Rotor; SERVOS],
            t: 0,
            seq: 0,
            request: Request::None,
            ack: None,
            refuse_diag: false,
            imu: ImuInput { valid: true, accel_mps2: [0.0, 0.0, 9.81], ..Default::default() },
            diag_log: Vec::new(),
        }
    }

    pub fn input(&self) -> CycleInput {
        let mut input = CycleInput { time_ns: self.t, imu: self.imu, command: OperatorCommand { seq: self.seq, request: self.request }, diag_ack: self.ack, ..Default::default() };
        for i in 0..SERVOS {
            input.servos[i] = ServoInput {
                fresh: !self.silent[i],
                state: Some(ServoState {
                    mode: self.mode[i],
                    position_rad: self.q[i] + self.offset[i],
                    velocity_rad_s: 0.0,
                    torque_nm: self.torque[i],
                    voltage_v: self.voltage,
                    temperature_c: self.temperature_c[i],
                    fault: self.fault[i],
                    home_state: Some(self.home_state[i]),
                }),
            };
        }
        input
    }

    pub fn command(&mut self, r: Request) {
        self.seq += 1;
        self.request = r;
    }

    /// One cycle: the controller's step, then the servos act on its commands.
    pub fn cycle(&mut self, c: &mut Controller) -> CycleOutput {
        let input = self.input();
        let out = c.step(&input);
        self.ack = out.diag.map(|d| {
            self.diag_log.push(d);
            if let DiagAction::SetOutput { position_rev } = d.action {
                let e = c.params().map.get(d.servo);
                self.offset[d.servo.index()] = position_rev * std::f64::consts::TAU * e.direction as f64 - self.q[d.servo.index()];
                self.home_state[d.servo.index()] = HomeState::Output;
            }
            DiagAck { seq: d.seq, ok: !self.refuse_diag }
        });
        for (i, cmd) in out.commands.iter().enumerate() {
            if self.mode[i] == Mode::Fault && !matches!(cmd, ServoCommand::Stop) {
                continue;
            }
            self.fault[i] = if self.fault[i] >= 32 && self.fault[i] <= 48 { self.fault[i] } else { 0 };
            match cmd {
                ServoCommand::Stop => {
                    self.mode[i] = Mode::Stopped;
                    self.fault[i] = 0;
                }
                ServoCommand::Query => {}
                ServoCommand::Damp { .. } => self.mode[i] = Mode::ZeroVelocity,
                ServoCommand::Position(t) => {
                    self.mode[i] = Mode::Position;
                    self.torque[i] = t.feedforward_torque_nm.unwrap_or(0.0);
                    match t.position_rad {
                        _ if self.stuck[i] => {}
                        Some(p) if p.is_finite() => self.q[i] = p - self.offset[i],
                        _ => {
                            // velocity only: a knee runs into its stop
                            let l = i / 3;
                            let v = t.velocity_rad_s.unwrap_or(0.0);
                            let next = self.q[i] + v * PERIOD_NS as f64 * 1e-9;
                            let stop = self.knee_stop[l];
                            if (v < 0.0 && next <= stop) || (v > 0.0 && next >= stop) {
                                self.q[i] = stop;
                                self.fault[i] = 102;
                            } else {
                                self.q[i] = next;
                            }
                        }
                    }
                }
            }
        }
        self.t += PERIOD_NS;
        out
    }

    pub fn run(&mut self, c: &mut Controller, seconds: f64) -> CycleOutput {
        let mut last = None;
        for _ in 0..(seconds / (PERIOD_NS as f64 * 1e-9)).round() as usize {
            last = Some(self.cycle(c));
        }
        last.expect("at least one cycle")
    }

    /// Runs until the controller reaches `state` (or fails after `seconds`).
    pub fn until(&mut self, c: &mut Controller, state: State, seconds: f64) -> CycleOutput {
        for _ in 0..(seconds / (PERIOD_NS as f64 * 1e-9)) as usize {
            let out = self.cycle(c);
            if out.record.state == state {
                return out;
            }
        }
        panic!("never reached {state} within {seconds} s (now {})", c.state());
    }
}
