//! Launch without `mpirun`: rank, world and the NCCL id from `PWM_*` variables and one TCP
//! rendezvous.
//!
//! Variables (torchrun's `RANK`/`WORLD_SIZE`/`MASTER_ADDR`/`MASTER_PORT`, with a `PWM_` prefix):
//! `PWM_RANK`, `PWM_WORLD_SIZE`, `PWM_LOCAL_RANK` (default: `PWM_RANK`, right on one node),
//! `PWM_MASTER_ADDR` (default `127.0.0.1`), `PWM_MASTER_PORT` (default 29500).
//!
//! The rendezvous carries only the NCCL unique id: rank 0 listens on the port, every other rank
//! connects (retrying until rank 0 is up), says who it is, and receives the id. Everything else
//! then runs over NCCL, so this launch needs CUDA; CPU runs use `mpirun`. That keeps this file
//! small: no host collectives over TCP, no reconnects.

use anyhow::{bail, ensure, Context, Result};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

const MAGIC: &[u8; 4] = b"PWM1";

/// Where this process sits in a `PWM_*` launch.
#[derive(Debug, Clone, PartialEq)]
pub struct TcpBootstrap {
    pub rank: usize,
    pub world: usize,
    pub local_rank: usize,
    pub master_addr: String,
    pub master_port: u16,
}

fn var<T: std::str::FromStr>(name: &str) -> Result<Option<T>> {
    match std::env::var(name) {
        Ok(v) => v.trim().parse().map(Some).map_err(|_| anyhow::anyhow!("environment variable {name}={v:?} is not a valid value")),
        Err(_) => Ok(None),
    }
}

impl TcpBootstrap {
    /// The launch described by `PWM_*` variables, or `None` when `PWM_WORLD_SIZE` is unset.
    pub fn from_env() -> Result<Option<TcpBootstrap>> {
        let Some(world) = var::<usize>("PWM_WORLD_SIZE")? else { return Ok(None) };
        let rank = var::<usize>("PWM_RANK")?.context("PWM_WORLD_SIZE is set but PWM_RANK is not")?;
        ensure!(world >= 1 && rank < world, "PWM_RANK={rank} must be below PWM_WORLD_SIZE={world}");
        Ok(Some(TcpBootstrap {
            rank,
            world,
            local_rank: var("PWM_LOCAL_RANK")?.unwrap_or(rank),
            master_addr: std::env::var("PWM_MASTER_ADDR").unwrap_or_else(|_| "127.0.0.1".into()),
            master_port: var("PWM_MASTER_PORT")?.unwrap_or(29500),
        }))
    }

    /// Rank 0 sends `payload` to every rank; every rank returns it. Fails after `timeout`.
    pub fn share(&self, payload: Option<&[u8]>, timeout: Duration) -> Result<Vec<u8>> {
        let deadline = Instant::now() + timeout;
        if self.rank == 0 {
            let payload = payload.context("internal error: rank 0 must provide the payload")?;
            if self.world == 1 {
                return Ok(payload.to_vec());
            }
            let listener = TcpListener::bind(("0.0.0.0", self.master_port))
                .with_context(|| format!("rank 0 cannot listen on port {} (PWM_MASTER_PORT)", self.master_port))?;
            serve(&listener, self.world, payload, deadline)?;
            Ok(payload.to_vec())
        } else {
            fetch(&format!("{}:{}", self.master_addr, self.master_port), self.rank, self.world, deadline)
        }
    }
}

/// Rank 0: accepts `world - 1` ranks and sends each the payload.
fn serve(listener: &TcpListener, world: usize, payload: &[u8], deadline: Instant) -> Result<()> {
    listener.set_nonblocking(true)?;
    let mut seen = vec![false; world];
    seen[0] = true;
    while seen.iter().any(|s| !s) {
        match listener.accept() {
            Ok((mut s, peer)) => {
                s.set_nonblocking(false)?;
                s.set_read_timeout(Some(remaining(deadline)?))?;
                let mut hello = [0u8; 12];
                s.read_exact(&mut hello).with_context(|| format!("rendezvous: no greeting from {peer}"))?;
                ensure!(&hello[..4] == MAGIC, "rendezvous: {peer} is not a pwm rank (wrong greeting); is PWM_MASTER_PORT used by something else?");
                let rank = u32::from_le_bytes(hello[4..8].try_into()?) as usize;
                let their_world = u32::from_le_bytes(hello[8..12].try_into()?) as usize;
                ensure!(their_world == world, "rendezvous: rank {rank} at {peer} has PWM_WORLD_SIZE={their_world}, rank 0 has {world}");
                ensure!(rank > 0 && rank < world && !seen[rank], "rendezvous: {peer} claims rank {rank}, which is invalid or taken");
                seen[rank] = true;
                s.write_all(&(payload.len() as u32).to_le_bytes())?;
                s.write_all(payload)?;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                let missing: Vec<usize> = (0..world).filter(|&r| !seen[r]).collect();
                ensure!(Instant::now() < deadline, "rendezvous: ranks {missing:?} did not connect to rank 0 within the timeout (dist.timeout_s)");
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => return Err(e).context("rendezvous: accept failed"),
        }
    }
    Ok(())
}

/// Ranks > 0: connects to rank 0 (retrying until the deadline) and receives the payload.
fn fetch(addr: &str, rank: usize, world: usize, deadline: Instant) -> Result<Vec<u8>> {
    let target = addr
        .to_socket_addrs()
        .with_context(|| format!("rendezvous: cannot resolve PWM_MASTER_ADDR:PWM_MASTER_PORT = {addr}"))?
        .next()
        .with_context(|| format!("rendezvous: {addr} resolves to no address"))?;
    let mut s = loop {
        match TcpStream::connect_timeout(&target, Duration::from_millis(500)) {
            Ok(s) => break s,
            Err(e) if Instant::now() >= deadline => bail!("rendezvous: rank {rank} could not reach rank 0 at {addr} within the timeout: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    s.set_read_timeout(Some(remaining(deadline)?))?;
    let mut hello = Vec::with_capacity(12);
    hello.extend_from_slice(MAGIC);
    hello.extend_from_slice(&(rank as u32).to_le_bytes());
    hello.extend_from_slice(&(world as u32).to_le_bytes());
    s.write_all(&hello)?;
    let mut len = [0u8; 4];
    s.read_exact(&mut len).with_context(|| format!("rendezvous: rank 0 at {addr} refused rank {rank} or closed the connection (see rank 0's error)"))?;
    let mut payload = vec![0u8; u32::from_le_bytes(len) as usize];
    s.read_exact(&mut payload).context("rendezvous: payload cut short")?;
    Ok(payload)
}

fn remaining(deadline: Instant) -> Result<Duration> {
    let d = deadline.saturating_duration_since(Instant::now());
    ensure!(!d.is_zero(), "rendezvous: timed out");
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_rank_receives_rank0s_payload() -> Result<()> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let addr = listener.local_addr()?.to_string();
        let deadline = Instant::now() + Duration::from_secs(10);
        let payload: Vec<u8> = (0..128u32).map(|i| (i * 7) as u8).collect();
        let p = payload.clone();
        let root = std::thread::spawn(move || serve(&listener, 4, &p, deadline));
        let clients: Vec<_> = (1..4).map(|r| {
            let a = addr.clone();
            std::thread::spawn(move || fetch(&a, r, 4, deadline))
        }).collect();
        for c in clients {
            assert_eq!(c.join().unwrap()?, payload);
        }
        root.join().unwrap()
    }

    #[test]
    fn world_mismatch_and_missing_ranks_are_clear_errors() -> Result<()> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let addr = listener.local_addr()?.to_string();
        let deadline = Instant::now() + Duration::from_secs(5);
        let root = std::thread::spawn(move || serve(&listener, 2, b"id", deadline));
        let e = fetch(&addr, 1, 3, deadline).unwrap_err();
        assert!(format!("{e:#}").contains("refused rank 1"), "{e:#}");
        let e = root.join().unwrap().unwrap_err();
        assert!(format!("{e:#}").contains("PWM_WORLD_SIZE=3, rank 0 has 2"), "{e:#}");

        let listener = TcpListener::bind("127.0.0.1:0")?;
        let e = serve(&listener, 3, b"id", Instant::now() + Duration::from_millis(200)).unwrap_err();
        assert!(format!("{e:#}").contains("ranks [1, 2] did not connect"), "{e:#}");
        Ok(())
    }
}
