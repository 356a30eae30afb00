//! The live Foxglove view: the log's channels served over foxglove's
//! WebSocket server (`quadd log --live ADDR`), in the logger process only —
//! the daemon never starts it, and without the `live` feature it is not built.

use std::sync::Arc;

use foxglove::{Context, PartialMetadata, RawChannel, WebSocketServer, WebSocketServerHandle};
use quad_telemetry::log::{Mirror, channel_specs};

pub struct LiveView {
    _ctx: Arc<Context>,
    server: Option<WebSocketServerHandle>,
    channels: Vec<Arc<RawChannel>>,
    /// CLOCK_REALTIME − CLOCK_MONOTONIC at start: Foxglove shows wall-clock time.
    offset_ns: i128,
}

fn clock(id: libc::clockid_t) -> i128 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid timespec.
    unsafe { libc::clock_gettime(id, &mut ts) };
    ts.tv_sec as i128 * 1_000_000_000 + ts.tv_nsec as i128
}

impl LiveView {
    /// Binds `addr` (`HOST:PORT`; port 0 picks one) and declares every channel.
    pub fn start(addr: &str) -> Result<(LiveView, u16), String> {
        let (host, port) = addr.rsplit_once(':').ok_or_else(|| format!("--live {addr}: give HOST:PORT (e.g. 127.0.0.1:8765)"))?;
        let port: u16 = port.parse().map_err(|_| format!("--live {addr}: `{port}` is not a port number"))?;
        let host = host.trim_start_matches('[').trim_end_matches(']');
        if host.is_empty() {
            return Err(format!("--live {addr}: no host (0.0.0.0 to listen on every interface, 127.0.0.1 for this machine only)"));
        }
        let ctx = Context::new();
        let mut channels = Vec::new();
        for c in channel_specs() {
            let ch =
                ctx.channel_builder(c.topic).message_encoding(&c.message_encoding).schema(c.schema).metadata(c.metadata).build_raw().map_err(|e| format!("live view: channel {}: {e}", c.topic))?;
            channels.push(ch);
        }
        let server = WebSocketServer::new().name("quadd").bind(host, port).context(&ctx).start_blocking().map_err(|e| format!("--live {addr}: {e}"))?;
        let port = server.port();
        let offset_ns = clock(libc::CLOCK_REALTIME) - clock(libc::CLOCK_MONOTONIC);
        Ok((LiveView { _ctx: ctx, server: Some(server), channels, offset_ns }, port))
    }
}

impl Mirror for LiveView {
    fn message(&mut self, channel: usize, t_ns: u64, data: &[u8]) {
        if let Some(c) = self.channels.get(channel)
            && c.has_sinks()
        {
            let t = (t_ns as i128 + self.offset_ns).clamp(0, u64::MAX as i128) as u64;
            c.log_with_meta(data, PartialMetadata { log_time: Some(t) });
        }
    }
}

impl Drop for LiveView {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            // stop accepting and close the clients' connections (dropping the
            // shutdown handle would abort them instead)
            s.stop().wait_blocking();
        }
    }
}
